"""The CLI sub-commands (registered into :mod:`torchmorph.cli`)."""
from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager

from ._batch import BatchJob
from .cli import command
from ._checks import bounding_box_diagonal, check_spread
from .errors import DegenerateError, LandmarkError, LandmarkWarning, MeshError, MissingFileError, TorchmorphError
from .io.meshes import scan_stem


def _info(args) -> int:
    from pathlib import Path

    import torch

    from .io import load_landmarks, load_mesh, result_kind

    kind = result_kind(args.mesh) if Path(args.mesh).suffix.lower() == ".npz" else None
    if kind is not None:
        out = _result_info(args, kind)
    elif _file_kind(args.mesh) == "model":
        out = _model_info(args)
    elif _file_kind(args.mesh) == "landmarks":
        out = _landmark_info(args)
    else:
        mesh = load_mesh(args.mesh)
        out = {"file": str(args.mesh), "vertices": mesh.num_vertices, "faces": mesh.num_faces,
               "bbox_diagonal": mesh.bounding_box_diagonal(),
               "bbox_min": mesh.vertices.min(0).values.tolist(), "bbox_max": mesh.vertices.max(0).values.tolist()}
        if args.landmarks:
            lm = load_landmarks(args.landmarks, mesh=mesh)
            out["landmarks"] = len(lm)
            out["landmark_names"] = list(lm.names) if lm.names else None
            if mesh.num_faces and len(lm) >= 2:          # how far they lie off the surface (units, frame)
                from .align.outliers import surface_offset
                from .ops import closest_point_on_mesh

                d = closest_point_on_mesh(lm.points.double(), mesh.vertices.double(), mesh.faces).distances
                med, ratio = surface_offset(d, lm.points)
                out["landmark_surface_distance"] = {"median": med, "max": float(d.max()),
                                                    "median_over_landmark_size": ratio}
    out["torch"] = torch.__version__
    print(json.dumps(out, indent=1))
    return 0


def _landmark_info(args) -> dict:
    """What ``info`` prints of a landmark file: count, names, where the points lie."""
    import torch

    from .align import landmark_size
    from .errors import FileFormatError
    from .io import load_landmarks

    if args.landmarks:
        raise TorchmorphError(f"--landmarks {args.landmarks}: {args.mesh} is itself a landmark file, not a mesh")

    def no_mesh():                      # called for a file of vertex ids alone
        raise FileFormatError(args.mesh, f"holds vertex ids; give it with the mesh they index into: torchmorph info "
                                         f"MESH --landmarks {args.mesh}")

    lm = load_landmarks(args.mesh, mesh=no_mesh, dtype=torch.float64)
    p = lm.points
    return {"file": str(args.mesh), "landmarks": len(lm), "landmark_names": list(lm.names) if lm.names else None,
            "bbox_min": p.min(0).values.tolist(), "bbox_max": p.max(0).values.tolist(),
            "rms_distance_to_centroid": landmark_size(p)}


def _result_info(args, kind: str) -> dict:
    """What ``info`` prints of a correspondence or fit file (``kind``, :func:`~torchmorph.io.result_kind`)."""
    from .io import load_correspondence, load_fit

    if args.landmarks:
        raise TorchmorphError(f"--landmarks {args.landmarks}: {args.mesh} is a result file, not a mesh")
    pose = lambda T: {"scale": float(T.scale.reshape(-1)[0]), "translation": T.translation.reshape(-1).tolist()}  # noqa: E731
    if kind == "correspondence":
        c = load_correspondence(args.mesh)
        d = c.diagnostics
        return {"file": str(args.mesh), "correspondence": True, "reference_vertices": int(c.points.shape[0]),
                "coverage": c.coverage, "refined": c.deformation is not None,
                "control_points": None if c.tps is None else c.tps.num_control_points,
                "scan_to_reference": pose(c.transform),
                **{k: d[k] for k in ("landmark_rms_procrustes", "landmark_rms_tps", "suspect_landmarks") if k in d}}
    r = load_fit(args.mesh)
    return {"file": str(args.mesh), "fit": True, "model_vertices": int(r.reconstruction.shape[0]),
            "components": int(r.coefficients.numel()), "converged": r.converged, "iterations": len(r.history),
            "final_rms": r.history[-1]["rms"] if r.history else None,
            "coefficient_norm": float(r.coefficients.norm()), "model_to_scan": pose(r.transform),
            "stddev_mean": float(r.reconstruction_stddev.mean())}


def _model_info(args) -> dict:
    """What ``info`` prints of a model file (a torchmorph model, a statismo .h5, or the Surrey Face Model's .npz)."""
    from .io import load_any_model

    if args.landmarks:
        raise TorchmorphError(f"--landmarks {args.landmarks}: a model file carries its own landmarks")
    model = load_any_model(args.mesh)
    mean = model.mean
    share = model.explained_variance_ratio().cumsum(0)
    meta = getattr(model, "metadata", {}) or {}
    return {"file": str(args.mesh), "model": True, "vertices": model.num_vertices, "faces": int(model.faces.shape[0]),
            "components": model.num_components,
            "stddev_first": [round(float(v), 4) for v in model.stddev[:5]],     # of unit-norm components
            # a 1-sd step of each mode, as the RMS displacement of a vertex (model units)
            "rms_vertex_displacement_first": [round(float(v) / model.num_vertices ** 0.5, 4) for v in model.stddev[:5]],
            "variance_explained_by_first": {str(k): round(float(share[k - 1]), 4)
                                            for k in (1, 2, 5, 10, 20, 50) if k <= model.num_components},
            "bbox_diagonal": bounding_box_diagonal(mean),
            "landmarks": int(model.landmark_ids.numel()),
            "landmark_names": list(model.landmark_names) if model.landmark_names else None,
            "scans": len(meta["scans"]) if isinstance(meta.get("scans"), list) else None,
            "missing_fraction": (model.fit_report or {}).get("missing_fraction"),
            **({"statismo": meta["statismo"]} if "statismo" in meta else {})}   # a statismo file's path, version


_info.configure = lambda p: (p.add_argument("mesh", help="mesh file (.obj .ply .stl .off .wrl .abs .bnt, or one of them .gz), a model "
                                                         "(.pt .npz .h5), a result .npz of correspond or fit, or a "
                                                         "landmark file"),
                             p.add_argument("--landmarks", help="landmark file (of a mesh)"))
command("info", "print vertex/face counts and the bounding box of a mesh (and its landmarks), a model's "
                "sizes, variances and landmarks, or a correspondence's or fit's summary")(_info)


def _export(args) -> int:
    from pathlib import Path

    from .io import export_meshes, load_any_model

    model = load_any_model(args.model)
    if args.modes > model.num_components:
        raise TorchmorphError(f"--modes {args.modes}: {args.model} has {model.num_components} components")
    if not model.faces.numel() and args.format == ".stl":
        raise TorchmorphError(f"{args.model}: the model has no faces, and an STL file holds only triangles; "
                              f"use --format ply or off")
    out = Path(args.out)
    paths = export_meshes(out, model, n_samples=args.samples, seed=args.seed, ext=args.format, modes=args.modes,
                          sd=args.sd)
    print(f"wrote {len(paths)} meshes to {out}/: the mean, {args.modes} mode{'s' * (args.modes != 1)} at "
          f"+-{args.sd:g} sd, {args.samples} random sample{'s' * (args.samples != 1)} "
          f"({model.num_vertices:,} vertices each)")
    # an earlier export's meshes that this one did not rewrite (more modes or samples, another
    # format or sd) would pass for this model's
    from ._batch import set_aside
    from .io import MESH_EXTENSIONS

    written = {Path(p).resolve() for p in paths}
    earlier = [f for pattern in ("mean.*", "mode_[0-9][0-9]_*sd.*", "sample_[0-9][0-9][0-9].*")
               for f in sorted(out.glob(pattern)) if f.suffix.lower() in MESH_EXTENSIONS and f.resolve() not in written]
    moved = set_aside(earlier, out)
    if moved:
        print(f"moved {len(moved)} meshes of an earlier export to {out / 'stale'}/: {', '.join(moved)}")
    return 0


def _export_configure(p):
    p.add_argument("model", help="model file (.pt, .npz or a statismo .h5; or the Surrey Face Model's .npz)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--modes", type=_number(int, 0, True), default=3,
                   help="write the first K modes at +sd and -sd (default 3; 0: none)")
    p.add_argument("--sd", type=_number(float, 0), default=3.0, help="standard deviations of the mode meshes (default 3)")
    p.add_argument("--samples", type=_number(int, 0, True), default=0, help="random shapes to write (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random shapes")
    p.add_argument("--format", type=lambda t: "." + t.lower().lstrip("."), choices=(".ply", ".obj", ".off", ".stl"),
                   default=".ply", help="mesh format: ply (default), obj, off or stl")


_export.configure = _export_configure
command("export", "write a model's mean, its modes at +-S standard deviations and random shapes as meshes")(_export)


def _with_model_landmarks(model, path):
    """``model`` with the landmarks of its mean in file ``path`` (positions or vertex ids) as its own."""
    from .fit import model_with_landmarks
    from .io import load_landmarks

    return model_with_landmarks(model, load_landmarks(path, mesh=model.mesh()), str(path))


def _model_extensions() -> tuple:
    """The extensions of model files: torchmorph's ``.pt`` and ``.npz``, statismo's ``.h5``."""
    from .io.statismo import STATISMO_EXTENSIONS

    return (".pt", ".npz", *STATISMO_EXTENSIONS)


def _file_kind(path) -> str:
    """``"model"``, ``"mesh"`` or ``"landmarks"``: what a file of this name holds (by extension;
    the three sets do not overlap), or ``""``."""
    from pathlib import Path

    from .io import LANDMARK_EXTENSIONS
    from .io.meshes import is_mesh_name

    path = Path(path)
    name = path.name.lower()
    if path.suffix.lower() in _model_extensions():
        return "model"
    if is_mesh_name(path):
        return "mesh"
    return "landmarks" if any(name.endswith(e) for e in LANDMARK_EXTENSIONS) else ""


def _convert(args) -> int:
    from pathlib import Path

    from .io import load_any_model, save_model
    from .io.meshes import MESH_WRITE_EXTENSIONS

    src, dst = Path(args.model), Path(args.out)
    kind = _file_kind(src)
    writes = {"model": _model_extensions(), "mesh": MESH_WRITE_EXTENSIONS}
    if not kind:
        raise TorchmorphError(f"{src}: neither a model, a mesh nor a landmark file, by its extension")
    if kind in writes and dst.suffix.lower() not in writes[kind]:
        raise TorchmorphError(f"{dst}: unknown {kind} extension {dst.suffix!r}; expected one of "
                              f"{', '.join(writes[kind])}")
    if kind == "landmarks" and _file_kind(dst) != "landmarks":
        raise TorchmorphError(f"{dst}: not a landmark file name (expected one of the landmark extensions)")
    if dst.exists() and dst.resolve() == src.resolve():
        raise TorchmorphError(f"{dst}: is the input; choose another output file")
    if (args.model_landmarks and kind != "model") or (args.mesh and kind != "landmarks"):
        raise TorchmorphError(f"{src}: --model-landmarks is for model files, --mesh for landmark files")
    if kind != "model":
        return _convert_file(kind, src, dst, args.mesh)
    model = load_any_model(src)
    if args.model_landmarks:
        model = _with_model_landmarks(model, args.model_landmarks)
    save_model(dst, model, getattr(model, "metadata", None))
    print(f"wrote {dst}: {model.num_vertices:,} vertices, {model.faces.shape[0]:,} faces, {model.num_components} "
          f"components, {model.landmark_ids.numel()} landmarks")
    return 0


def _convert_file(kind: str, src, dst, mesh) -> int:
    """``convert`` of a mesh file (e.g. an FRGC range image or a VRML scan to PLY) or a landmark
    file (e.g. MeshLab's .pp to 3D Slicer's .fcsv; vertex ids need the ``mesh`` they index)."""
    from functools import partial

    import torch

    from .io import load_landmarks, load_mesh, save_landmarks, save_mesh

    if kind == "mesh":
        m = load_mesh(src, dtype=torch.float64)
        save_mesh(dst, m)
        print(f"wrote {dst}: {m.num_vertices:,} vertices, {m.num_faces:,} faces")
        return 0
    lm = load_landmarks(src, mesh=partial(load_mesh, mesh) if mesh else None, dtype=torch.float64)
    save_landmarks(dst, lm)
    print(f"wrote {dst}: {len(lm)} landmarks{', named' if lm.names else ', unnamed'}")
    return 0


def _convert_configure(p):
    p.add_argument("model", metavar="INPUT",
                   help="a model file (.pt, .npz, a statismo .h5: scalismo's, a Basel Face Model's; or the Surrey "
                        "Face Model's .npz), a mesh file (any torchmorph reads: .wrl, .abs, .bnt scans too) or a "
                        "landmark file")
    p.add_argument("out", help="the file to write, of the same kind: a model .pt, .npz or .h5 (statismo's format, "
                               "which scalismo reads); a mesh .ply, .obj, .stl or .off; a landmark file of any "
                               "landmark format (.pp for MeshLab, .fcsv or .mrk.json for 3D Slicer, ...)")
    p.add_argument("--model-landmarks", metavar="FILE",
                   help="landmarks of the model's mean (positions on it, or its vertex ids) to store as its own")
    p.add_argument("--mesh", help="the mesh a landmark file of vertex ids indexes into")


_convert.configure = _convert_configure
command("convert", "write a model, mesh or landmark file in another format (a model as .pt, .npz or statismo "
                   ".h5, optionally with landmarks; a scan as PLY; landmarks for MeshLab or 3D Slicer)")(_convert)


def _crop_options(p) -> None:
    """``--crop-radius`` / ``--crop-center`` (``clean``, ``build``): cropping away ears, hair, neck."""
    p.add_argument("--crop-radius", type=_number(float, 0), default=None,
                   help="keep the scan within this radius (scan units) of --crop-center: ears, hair, neck cropped")
    p.add_argument("--crop-center", default=None,
                   help="with --crop-radius: a landmark name or 0-based index (e.g. nose_tip), or x,y,z")


def _crop_steps(a) -> dict:
    """The cleaning steps of ``--crop-radius`` / ``--crop-center``; a radius without a centre, or
    a centre without a radius, is an error before any work."""
    if (a.crop_radius is None) != (a.crop_center is None):
        raise TorchmorphError("--crop-radius and --crop-center go together: the radius around the centre (a "
                              "landmark name or index, e.g. nose_tip, or x,y,z) is kept")
    return dict(crop_radius=a.crop_radius, crop_center=_parse_center(a.crop_center))


def _parse_center(text):
    if text is None:
        return None
    parts = text.split(",")
    if len(parts) == 3:
        return [float(p) for p in parts]
    return int(text) if text.lstrip("-").isdigit() else text


class _CleanJob(BatchJob):
    """``clean``'s work on one mesh file (see :class:`~torchmorph._batch.BatchJob`)."""

    def setup(self) -> None:
        from pathlib import Path

        a = self.args
        self.lm_dir = _landmark_folder(a)
        self.out = Path(a.out)
        self.steps = dict(merge_tolerance=a.merge_tolerance or None, spike_threshold=a.spike_threshold or None,
                          min_component_faces=a.min_component_faces or None,
                          min_component_diameter=a.min_component_diameter or None, fill_holes=a.fill_holes,
                          target_vertices=a.target_vertices, remesh=a.remesh, smooth_steps=a.smooth_steps,
                          **_crop_steps(a))

    def report_path(self, p):
        return self.out / f"{scan_stem(p)}.report.json"

    def landmark_outputs(self, p) -> list:
        """Where ``p``'s cleaned landmarks go: named ones, unnamed ones."""
        return [self.out / f"{scan_stem(p)}_landmarks.json", self.out / f"{scan_stem(p)}_landmarks.txt"]

    def outputs(self, p) -> list:
        return [self.out / f"{scan_stem(p)}.ply", *self.landmark_outputs(p), self.report_path(p)]

    def __call__(self, p) -> dict:
        from ._batch import find_landmark_file, set_aside
        from .clean import clean_mesh
        from .io import atomic_write_text, load_landmarks, load_mesh, save_landmarks, save_mesh

        mesh = load_mesh(p)
        lm_file = find_landmark_file(p, self.lm_dir)
        lm = load_landmarks(lm_file, mesh=mesh) if lm_file else None
        with _landmark_file_named(lm_file, every=True):
            res = clean_mesh(mesh, lm, **self.steps)
        save_mesh(self.out / f"{scan_stem(p)}.ply", res.mesh)
        named, unnamed = self.landmark_outputs(p)
        lm_out = None if res.landmarks is None else named if res.landmarks.names else unnamed
        if lm_out is not None:
            save_landmarks(lm_out, res.landmarks)
        # an earlier run's landmark file that this one did not write (no landmarks now, or unnamed ones
        # where they were named): not this scan's now
        moved = set_aside([f for f in (named, unnamed) if f != lm_out], self.out)
        rep = res.report.to_dict()
        rep.update(input=str(p), landmarks=str(lm_file) if lm_file else None)
        if moved:
            rep["set_aside"] = [str(self.out / "stale" / m) for m in moved]
        atomic_write_text(self.report_path(p), json.dumps(rep, indent=1))
        steps = res.report.steps
        return {"file": str(p), "report": self.report_path(p).name, "landmarks": rep["landmarks"],
                "vertices": [steps[0].vertices_before, steps[-1].vertices_after] if steps else None,
                "faces": [steps[0].faces_before, steps[-1].faces_after] if steps else None,
                "seconds": res.report.seconds}


def _clean(args) -> int:
    from ._batch import find_landmark_file, refuse_inputs_in, run_recorded, scan_inputs

    inputs = scan_inputs(args.inputs)                        # folders give their mesh files; before any work
    jobs = _jobs(args)
    job = _CleanJob(args)
    refuse_inputs_in(job.out, {**{p.parent: "input scans" for p in inputs}, job.lm_dir: "landmark files (--landmarks)"})
    job.out.mkdir(parents=True, exist_ok=True)
    return run_recorded(inputs, job, out=job.out, options=job.steps, header={"steps": job.steps},
                        inputs_of=lambda p: [p, find_landmark_file(p, job.lm_dir)], overwrite=args.overwrite,
                        progress=not args.no_progress, desc="clean", jobs=jobs)


def _clean_configure(p):
    p.add_argument("inputs", nargs="+", help="mesh files to clean, or folders of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--landmarks", help="folder of landmark files (default: next to each mesh, same stem)")
    p.add_argument("--merge-tolerance", type=_number(float, 0, True), default=1e-6,
                   help="relative to the bbox diagonal (0: off)")
    p.add_argument("--spike-threshold", type=_number(float, 0, True), default=6.0,
                   help="in median edge lengths (0: off)")
    p.add_argument("--min-component-faces", type=_number(int, 0, True), default=25, help="(0: off)")
    p.add_argument("--min-component-diameter", type=_number(float, 0, True, high=1), default=0.2,
                   help="relative to the largest component, at most 1 (0: off)")
    p.add_argument("--fill-holes", type=_number(int, 0, True), default=None, help="max hole size in edges")
    p.add_argument("--target-vertices", type=_number(int, 0, True), default=None,
                   help="decimate/remesh to about this many")
    p.add_argument("--remesh", choices=["decimate", "isotropic"], default="decimate",
                   help="how --target-vertices is reached (default decimate)")
    p.add_argument("--smooth-steps", type=_number(int, 0, True), default=0, help="Taubin smoothing steps")
    _crop_options(p)
    p.add_argument("--overwrite", action="store_true", help="redo files already done")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _jobs_option(p)


_clean.configure = _clean_configure
command("clean", "clean raw scans (duplicates, non-manifold parts, spikes, small pieces, cropping)")(_clean)


def _number(kind, low, inclusive: bool = False, finite: bool = True, high=None):
    """An argparse type: a ``kind`` above ``low`` (at least ``low`` with ``inclusive``), at most
    ``high`` where given, finite unless ``finite`` is False (a threshold of inf: none), so that a
    value no scan can use stops the command before any work, naming the option."""
    import math

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None
        if math.isnan(v) or (finite and math.isinf(v)) or (v < low if inclusive else v <= low):
            raise argparse.ArgumentTypeError(f"must be {'at least' if inclusive else 'above'} {low}, got {text}")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"must be at most {high}, got {text}")
        return v
    return parse


def _device(name: str):
    """The torch device named on the command line, checked before any work."""
    from ._checks import available_device

    try:
        return available_device(name)
    except ValueError as e:
        raise TorchmorphError(f"--device {name}: {e}") from e


def _jobs(args) -> int:
    """``--jobs N`` checked before any work: 1 on a GPU (one device runs one scan at a time, faster
    than several processes sharing it)."""
    import torch

    try:
        on_cpu = torch.device(getattr(args, "device", "cpu")).type == "cpu"
    except RuntimeError:                    # no such device: --device's own check says so
        on_cpu = True
    if args.jobs > 1 and not on_cpu:
        raise TorchmorphError(f"--jobs {args.jobs} with --device {args.device}: worker processes run on the CPU "
                              f"(one GPU works through the scans one at a time)")
    return args.jobs


def _jobs_option(p) -> None:
    p.add_argument("-j", "--jobs", type=_number(int, 1, True), default=1,
                   help="scans worked on at once, each in a worker process of its own (default 1; torch's threads "
                        "are shared among them, memory grows with each; CPU only)")


def _landmark_folder(args):
    """``--landmarks DIR`` as a Path (None when not given), checked before any work: a folder that
    does not exist would fail every scan alike."""
    from pathlib import Path

    if not args.landmarks:
        return None
    folder = Path(args.landmarks)
    if not folder.is_dir():
        raise MissingFileError(folder, message="--landmarks: no such folder of landmark files"
                                               if not folder.exists() else "--landmarks: is a file, not a folder")
    return folder


@contextmanager
def _units_said_once():
    """:class:`~torchmorph.errors.UnitsWarning` silenced: a command says it once, before any work
    (the value that warns is the same for every scan), not in every scan or worker."""
    import warnings

    from .errors import UnitsWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnitsWarning)
        yield


@contextmanager
def _landmark_file_named(lm_file, every: bool = False):
    """A :class:`~torchmorph.errors.LandmarkError` of the library about "scan landmarks" or "the
    scan's landmarks" names the landmark file instead (the command's failure line names the scan);
    ``every``: any other starts with the file too (all the work's landmarks are that file's)."""
    try:
        yield
    except LandmarkError as e:
        text = str(e)
        said = next((w for w in ("scan landmarks", "the scan's landmarks") if text.startswith(w)), None)
        if type(e) is not LandmarkError or lm_file is None or (said is None and not every) or str(lm_file) in text:
            raise
        raise LandmarkError(f"the landmarks of {lm_file}{text[len(said):]}" if said else f"{lm_file}: {text}") from e


class _CorrespondJob(BatchJob):
    """``correspond``'s work on one scan (see :class:`~torchmorph._batch.BatchJob`): the reference
    loaded, checked and prepared once per process."""

    def setup(self) -> None:
        from pathlib import Path

        from ._batch import file_sha1
        from .correspond import RefineConfig, check_reference
        from .workflow import control_rows

        a = self.args
        self.device = _device(a.device)
        self.ref, self.ref_lm, self.ref_lm_file = _load_reference(a.reference, a.reference_landmarks)
        # in each record: `model` takes only correspondences made on the reference it is given
        self.ref_sha1 = file_sha1(Path(a.reference))
        self.n_ref_landmarks = len(self.ref_lm)
        self.rows = control_rows(self.ref_lm, a.control_points, str(self.ref_lm_file))
        if self.rows is not None:                           # the control points alone (--control-points)
            self.ref_lm = self.ref_lm.select(self.rows)
        try:                                                # its landmarks fail every scan alike: say so once
            check_reference(self.ref, self.ref_lm)
        except (LandmarkError, DegenerateError, MeshError) as e:
            raise type(e)(f"{a.reference} with {self.ref_lm_file}: {e}") from e
        self.lm_dir = _landmark_folder(a)
        self.out = Path(a.out)
        self.cfg = RefineConfig() if a.refine else None
        self.ref_dev, self.ref_lm_dev = self.ref.to(self.device), self.ref_lm.to(self.device)   # moved once
        self.prepared = None                # the refinement's reference structures: on the first scan

    def prepare(self):
        from .correspond import prepare_reference

        if self.prepared is None and self.cfg is not None:
            self.prepared = prepare_reference(self.ref_dev.vertices, self.ref_dev.faces, self.ref_lm_dev.points,
                                              self.cfg)
        return self.prepared

    def outputs(self, p) -> list:
        return [self.out / f"{scan_stem(p)}.npz", self.out / f"{scan_stem(p)}_corresponded.ply"]

    def __call__(self, p) -> dict:
        import time

        from ._batch import reported_warnings, require_landmark_file
        from .align import row_labels
        from .correspond import correspond
        from .io import load_landmarks, load_mesh
        from .workflow import landmarks_in_common

        a, ref_lm = self.args, self.ref_lm
        scan = load_mesh(p)
        lm_file = require_landmark_file(p, self.lm_dir)
        lm = load_landmarks(lm_file, mesh=scan)
        if self.rows is not None and not (lm.names and ref_lm.names):     # unnamed: the same rows
            if len(lm) != self.n_ref_landmarks:
                raise LandmarkError(f"{lm_file}: {len(lm)} landmarks, the reference's file {self.n_ref_landmarks} "
                                    f"(unnamed landmarks are matched by order; --control-points picks rows of both)")
            lm = lm.select(self.rows)
        with reported_warnings(p, LandmarkWarning), _units_said_once():     # the threshold's: by _correspond
            ref_lm, lm, missing = landmarks_in_common(ref_lm, lm, lm_file)
            check_spread(lm.points, str(lm_file))
            t = time.perf_counter()
            with _landmark_file_named(lm_file):
                c = correspond(self.ref_dev, ref_lm.to(self.device) if missing else self.ref_lm_dev,
                               scan.to(self.device), lm.to(self.device), threshold=a.threshold,
                               relative_threshold=a.relative_threshold, kernel=a.kernel,
                               regularization=a.regularization, target=a.target, localize=a.localize,
                               refine=self.cfg, prepared=self.prepare()).to("cpu")
        dt = time.perf_counter() - t
        _save_correspondence_outputs(self.out, scan_stem(p), c, self.ref)
        suspects = row_labels(c.diagnostics["suspect_landmarks"], ref_lm.names)
        swapped = [row_labels(pair, ref_lm.names) for pair in c.diagnostics["swapped_landmarks"]]
        return {"file": str(p), "reference_sha1": self.ref_sha1, "coverage": c.coverage, "seconds": dt,
                "landmarks_missing": missing,
                "scale": float(c.transform.scale[0]),
                "landmark_rms_procrustes": c.diagnostics["landmark_rms_procrustes"],
                "landmark_rms_tps": c.diagnostics["landmark_rms_tps"], "suspect_landmarks": suspects,
                "swapped_landmarks": swapped,
                "mean_match_distance": float(c.distances[c.valid].mean()) if c.valid.any() else None}


def _correspond(args) -> int:
    from pathlib import Path

    import numpy as np

    from ._batch import find_landmark_file, refuse_inputs_in, reported_warnings, run_recorded, scan_inputs, topology
    from .correspond.dense import acceptance_threshold
    from .errors import UnitsWarning

    scans = scan_inputs(args.scans)                         # folders give their mesh files; before any work
    jobs = _jobs(args)
    if args.refine and args.localize == "inverse_tps":
        raise TorchmorphError("--localize inverse_tps is the paper's path: add --no-refine (the refinement "
                              "localises its matches exactly)")
    job = _CorrespondJob(args)
    ref, out = job.ref, job.out
    with reported_warnings(args.reference, UnitsWarning):     # a threshold beyond the reference's size: once
        acceptance_threshold(ref, args.threshold, args.relative_threshold)
    refuse_inputs_in(out, {**{p.parent: "scans (--scans)" for p in scans}, job.lm_dir: "landmark files (--landmarks)"})
    out.mkdir(parents=True, exist_ok=True)
    # residuals and match distances are in the reference's units (scans come in mm, m or um)
    header = {"topology": topology(ref.num_vertices, ref.faces, "reference"),
              "reference": {"file": str(args.reference), "landmarks": str(job.ref_lm_file),
                            # where `torchmorph model` finds them from any working directory
                            "path": str(Path(args.reference).resolve()),
                            "landmarks_path": str(Path(job.ref_lm_file).resolve()),
                            "vertices": ref.num_vertices,
                            "bbox_diagonal": ref.bounding_box_diagonal(),
                            "units": "landmark residuals and match distances are in the reference's units"}}
    options = dict(threshold=args.threshold, relative_threshold=args.relative_threshold, kernel=args.kernel,
                   regularization=args.regularization, target=args.target, localize=args.localize, refine=args.refine)
    if args.control_points is not None:         # (absent otherwise: the stamps of earlier runs hold)
        options["control_points"] = list(args.control_points)

    def finish(summary: dict) -> None:
        from .workflow import scan_outliers

        done = summary["scans"]
        cov = [s["coverage"] for s in done.values()]
        summary["mean_coverage"] = float(np.mean(cov)) if cov else None
        # scans unlike the others: wrong landmarks, other units (records of earlier versions lack a scale)
        summary["size_outliers"], summary["coverage_outliers"], lines = scan_outliers(
            {k: s["scale"] for k, s in done.items() if s.get("scale")}, {k: s["coverage"] for k, s in done.items()})
        for line in lines:
            print(line, file=sys.stderr)
        mirrored = [r for r in summary.get("failed", []) if r.get("error") == "MirroredLandmarksError"]
        if len(mirrored) >= 2 and 2 * len(mirrored) > len(mirrored) + len(done):
            print(f"warning: {len(mirrored)} of {len(mirrored) + len(done)} scans fit a mirror image of the "
                  f"reference: is the reference {args.reference} itself mirrored, or are its landmarks' left and "
                  f"right exchanged?", file=sys.stderr)

    return run_recorded(scans, job, out=out, options=options, header=header, overwrite=args.overwrite,
                        inputs_of=lambda p: [p, find_landmark_file(p, job.lm_dir), args.reference, job.ref_lm_file],
                        progress=not args.no_progress, desc="correspond", finish=finish, jobs=jobs)


def _load_reference(path, landmarks_path=None) -> tuple:
    """``(mesh, landmarks, landmark file)`` of the reference; its landmark file is
    ``landmarks_path`` or, by default, the file of the same stem next to it."""
    from pathlib import Path

    from ._batch import find_landmark_file
    from .io import load_landmarks, load_mesh

    ref = load_mesh(path)
    lm_file = Path(landmarks_path) if landmarks_path else find_landmark_file(Path(path))
    if lm_file is None:
        raise MissingFileError(path, "landmark file for the reference (pass --reference-landmarks)")
    return ref, load_landmarks(lm_file, mesh=ref), lm_file


def _save_correspondence_outputs(out, stem: str, c, ref) -> None:
    """The corresponded shape in the reference's topology as a PLY (missing vertices placed by
    the deformation, the refined one, else the landmark warp's inverse, and coloured red), then
    the correspondence's npz."""
    import numpy as np
    import torch

    from .io import save_correspondence, save_mesh

    warp = c.deformation if c.deformation is not None else c.tps.inverse()
    guess = c.transform.inverse().apply(warp(ref.vertices[None].to(c.points.dtype)))[0]
    pts = torch.where(c.valid[:, None], c.points, guess)
    colors = np.where(c.valid.numpy()[:, None], [[200, 200, 200, 255]], [[255, 0, 0, 255]]).astype(np.uint8)
    save_mesh(out / f"{stem}_corresponded.ply", ref.with_vertices(pts), vertex_colors=colors)
    save_correspondence(out / f"{stem}.npz", c)


def _correspond_configure(p):
    p.add_argument("--reference", required=True, help="reference mesh")
    p.add_argument("--reference-landmarks", help="its landmarks (default: same stem next to it)")
    p.add_argument("--scans", required=True, nargs="+",
                   help="scans: folders of them, or files (an array job may give each process some)")
    p.add_argument("--landmarks", help="folder of scan landmark files (default: next to each scan)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--threshold", type=_number(float, 0, finite=False), default=None,
                   help="acceptance distance, reference units")
    p.add_argument("--relative-threshold", type=_number(float, 0), default=0.02,
                   help="... or relative to the reference size")
    p.add_argument("--kernel", choices=["cubic", "linear"], default="cubic",
                   help="kernel of the landmark TPS (the paper's cubic; the refinement has its own)")
    p.add_argument("--regularization", type=_number(float, 0, True), default=0.0, help="landmark TPS regularization")
    p.add_argument("--target", choices=["vertex", "surface"], default="vertex",
                   help="without refinement: each reference vertex's nearest scan vertex (the paper) or closest "
                        "surface point (refinement always takes the surface)")
    p.add_argument("--localize", choices=["barycentric", "inverse_tps"], default="barycentric",
                   help="without refinement: the matches in the scan's coordinates exactly, through the hit "
                        "triangle, or by the paper's inverse TPS (refinement localises exactly)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True,
                   help="dense non-rigid refinement (default; --no-refine: the paper's landmark TPS only, "
                        "then --target and --localize apply)")
    _control_points_option(p)
    p.add_argument("--device", default="cpu", help="torch device of the geometry, e.g. cuda (default: cpu)")
    p.add_argument("--overwrite", action="store_true", help="redo scans already done")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _jobs_option(p)


_correspond.configure = _correspond_configure
command("correspond", "dense correspondence of a reference onto every scan in a folder")(_correspond)


class _FitJob(BatchJob):
    """``fit``'s work on one scan (see :class:`~torchmorph._batch.BatchJob`): the model loaded once
    per process."""

    def setup(self) -> None:
        from pathlib import Path

        from .fit.scan import fit_distances
        from .io import load_any_model

        a = self.args
        self.lm_dir = _landmark_folder(a)
        self.device = _device(a.device)
        # a torchmorph model (.pt, .npz), or the Surrey Face Model's .npz (its landmarks: iBUG-68 rows, ibug_<row>)
        model = load_any_model(a.model)
        if a.components:
            model = model.truncate(min(a.components, model.num_components))
        if a.model_landmarks:                   # e.g. a Basel Face Model's: its file holds none
            model = _with_model_landmarks(model, a.model_landmarks)
        self.model = model.to(self.device)
        self.has_lm = self.model.landmark_ids.numel() > 0
        self.out = Path(a.out)
        with _units_said_once():               # by _fit, before any work
            self.noise_std, self.outlier_threshold = fit_distances(self.model, a.noise_std, a.outlier_threshold)

    def outputs(self, p) -> list:
        stem = scan_stem(p)
        return [self.out / f"{stem}.npz", self.out / f"{stem}_fit.ply", *_landmark_files(self.out, stem)]

    def __call__(self, p) -> dict:
        import time

        from ._batch import reported_warnings, set_aside, warning_line
        from .fit import fit_scan
        from .io import load_mesh

        a, model, device = self.args, self.model, self.device
        scan = load_mesh(p)
        with reported_warnings(p, LandmarkWarning) as notes:        # a file short of landmarks warns here too
            lm, ids, lm_file = ((None, None, None) if not self.has_lm or a.no_landmarks
                                else _fit_landmarks(p, scan, model, self.lm_dir))
            t = time.perf_counter()
            with _units_said_once(), _landmark_file_named(lm_file):
                r = fit_scan(model, scan.to(device), None if lm is None else lm.points.to(device),
                             None if ids is None else ids.to(device), noise_std=self.noise_std, max_iter=a.max_iter,
                             outlier_threshold=self.outlier_threshold).to("cpu")
            dt = time.perf_counter() - t
        sd = r.reconstruction_stddev.detach().cpu().numpy()
        written = _write_predicted_landmarks(self.out, scan_stem(p), model, scan, r, notes, a.landmarks_format) \
            if a.write_landmarks else {}
        _save_fit_outputs(self.out, scan_stem(p), r, model, sd)
        if not written.get("predicted_landmarks"):             # none now: an earlier run's are not this fit's
            moved = set_aside(_landmark_files(self.out, scan_stem(p)), self.out)
            notes += [f"{moved[0]} of an earlier run moved to {self.out / 'stale'} (no landmarks written now)"] \
                if moved else []
        last = r.history[-1] if r.history else {}
        if not r.converged and r.history:
            notes.append(_unsettled(r, self.noise_std))
            warning_line(p, notes[-1])
        return {"file": str(p), "landmarks": str(lm_file) if lm_file else None, **written,
                "landmarks_used": None if lm is None else len(lm),
                "pose": "landmarks" if lm is not None else "coarse_align",
                "coarse_pose": None if lm is not None else last.get("start", 0),   # > 0: retried, see RETRY_POSES
                "converged": r.converged, "iterations": len(r.history),
                "rms_residual": None if last.get("rms") is None else last["rms"] * float(r.transform.scale[0]),
                "matches": last.get("matches"),
                "scale": float(r.transform.scale[0]), "seconds": dt, "mean_stddev": float(sd.mean()),
                "warnings": notes}


def _unsettled(r, noise_std: float) -> str:
    """What a fit that did not converge says of it: how far its last steps still moved the model,
    and the option that usually settles it."""
    steps = [h["max_step"] for h in r.history[-3:]]
    return (f"the fit did not converge in {len(r.history)} iterations: its last steps would still move the model by "
            f"up to {max(steps):.3g} model units; a --noise-std (now {noise_std:g}) below the model's mismatch with "
            f"this scan can keep a fit from settling: try a larger one, or more --max-iter")


def _fit(args) -> int:
    from ._batch import find_landmark_file, refuse_inputs_in, reported_warnings, run_recorded, scan_inputs, topology
    from .errors import UnitsWarning
    from .fit.scan import fit_distances

    inputs = scan_inputs(args.inputs)                        # folders give their mesh files; before any work
    jobs = _jobs(args)
    job = _FitJob(args)
    model, has_lm = job.model, job.has_lm
    if job.lm_dir is not None and (args.no_landmarks or not has_lm):
        raise LandmarkError(f"{args.model}: the model has no landmarks, so --landmarks cannot be used"
                            if not has_lm else "--landmarks and --no-landmarks exclude each other")
    if args.write_landmarks and not has_lm:
        raise LandmarkError(f"{args.model}: the model has no landmarks, so --write-landmarks has none to write")
    refuse_inputs_in(job.out, {p.parent: "input scans" for p in inputs})
    if args.write_landmarks:                                # the predicted ones would replace the given ones
        refuse_inputs_in(job.out / "landmarks", {**{p.parent: "input scans and their landmark files" for p in inputs},
                                                 job.lm_dir: "landmark files (--landmarks)"})
    job.out.mkdir(parents=True, exist_ok=True)
    header = dict(topology=topology(model.num_vertices, model.faces, "model"),
                  model=str(args.model), components=model.num_components, model_landmarks=model.landmark_ids.numel(),
                  units="rms_residual (point to plane) and mean_stddev are in the scan's units; scale: model -> scan")
    with reported_warnings(args.model, UnitsWarning):       # a noise beyond the model's size: once, before any work
        fit_distances(model, args.noise_std, args.outlier_threshold)
    options = dict(components=model.num_components, noise_std=job.noise_std, max_iter=args.max_iter,
                   outlier_threshold=job.outlier_threshold, no_landmarks=args.no_landmarks,
                   rms_units="scan", pose_search="forward-first, retried",   # records before these are redone
                   write_landmarks=args.write_landmarks,
                   **({"landmarks_format": args.landmarks_format} if args.landmarks_format != ".json" else {}))
    return run_recorded(inputs, job, out=job.out, options=options, header=header,
                        inputs_of=lambda p: [p, find_landmark_file(p, job.lm_dir), args.model,
                                             *([args.model_landmarks] if args.model_landmarks else [])],
                        overwrite=args.overwrite, progress=not args.no_progress, desc="fit", jobs=jobs)


def _landmark_files(out, stem: str, but: str = "") -> list:
    """Scan ``stem``'s landmark files in ``out/landmarks`` in any format ``fit`` writes but ``but``."""
    from .io.landmarks import LANDMARK_WRITE_EXTENSIONS

    return [out / "landmarks" / f"{stem}{e}" for e in LANDMARK_WRITE_EXTENSIONS if e != but]


def _write_predicted_landmarks(out, stem: str, model, scan, r, notes: list, ext: str = ".json") -> dict:
    """The model's landmarks on ``scan`` from fit ``r`` (:func:`~torchmorph.fit.predict_landmarks`)
    into ``out/landmarks/<stem><ext>``, where ``correspond`` and ``build`` find them with
    ``--landmarks out/landmarks``; what the fit's record says of them. A point cloud has no
    surface to put them on: noted, nothing written. The scan's files in other formats (an
    earlier run's, which would be found first) are moved to ``out/stale``."""
    from ._batch import set_aside
    from .fit import predict_landmarks
    from .io import save_landmarks

    if scan.num_faces == 0:
        notes.append("a point cloud: no landmarks written (they need a surface to lie on)")
        return {"predicted_landmarks": None}
    pred = predict_landmarks(model, scan, result=r)
    path = out / "landmarks" / f"{stem}{ext}"
    save_landmarks(path, pred.landmarks)
    moved = set_aside(_landmark_files(out, stem, but=ext), out)
    notes += [f"{m} of an earlier run moved to {out / 'stale'} (this run writes {ext})" for m in moved]
    if pred.off_scan:
        notes.append(f"{len(pred.off_scan)} predicted landmarks lie off the scan, not written: {pred.off_scan}")
    return {"predicted_landmarks": str(path), "predicted_off_scan": pred.off_scan}


def _fit_landmarks(p, scan, model, lm_dir):
    """``(landmarks, the model's landmark ids they stand for, their file)`` of scan file ``p``, or
    ``(None, None, None)`` where no file lies next to the scan (it is then posed by coarse
    alignment). With a folder ``lm_dir`` given, the file must be there. An unnamed 68-row file is
    iBUG-68 for an iBUG model. A named file may hold only some of the model's landmarks (a
    partial scan annotated where it was scanned): at least 3, the others named in a
    :class:`~torchmorph.errors.LandmarkWarning`; an unnamed one must hold them all, in order."""
    import warnings

    from ._batch import find_landmark_file, require_landmark_file
    from .io import load_landmarks
    from .structures import Landmarks

    lm_file = require_landmark_file(p, lm_dir) if lm_dir is not None else find_landmark_file(p)
    if lm_file is None:
        return None, None, None
    lm = load_landmarks(lm_file, mesh=scan)
    names, ids = model.landmark_names, model.landmark_ids
    if not lm.names and len(lm) == 68 and names and all(n.startswith("ibug_") for n in names):
        lm = Landmarks(lm.points, tuple(f"ibug_{r}" for r in range(68)))     # an unnamed iBUG-68 file: rows 0-67
    if lm.names and names:                                                  # by name, in the model's order
        have = [n for n in names if n in lm.names]
        if len(have) < 3:
            raise LandmarkError(f"{lm_file}: names {len(have)} of the model's landmarks {have}, the pose needs 3 "
                                f"or more; the model's: {list(names)}")
        missing = [n for n in names if n not in lm.names]
        if missing:
            warnings.warn(f"{lm_file}: {len(missing)} of the model's {len(names)} landmarks are not in the file; "
                          f"fitted with the other {len(have)}: missing {missing}", LandmarkWarning)
        ids = ids[[names.index(n) for n in have]]
        lm = lm.select(have)
    elif len(lm) != ids.numel():
        raise LandmarkError(f"{lm_file}: {len(lm)} landmarks for the model's {ids.numel()}")
    if len(lm) >= 3:                                    # fewer: fit_scan says how many the pose needs
        check_spread(lm.points, str(lm_file))
    return lm, ids, lm_file


def _save_fit_outputs(out, stem: str, r, model, sd) -> None:
    """The fit's PLY (coloured by the posterior spread ``sd``: blue sure, red unsure), then its
    npz, written last: it marks the scan done."""
    from .io import heat_colors, save_fit, save_mesh
    from .structures import Mesh

    save_mesh(out / f"{stem}_fit.ply", Mesh(r.reconstruction.detach().cpu(), model.faces.cpu()),
              vertex_colors=heat_colors(sd))
    save_fit(out / f"{stem}.npz", r)


def _fit_configure(p):
    from .io.landmarks import LANDMARK_WRITE_EXTENSIONS

    p.add_argument("inputs", nargs="+", help="scans to fit (complete or partial), or folders of them")
    p.add_argument("--model", required=True, help="model file (.pt, .npz or a statismo .h5, e.g. runs/demo/model.pt; "
                                                  "or the Surrey Face Model's .npz, whose landmarks are iBUG-68 rows)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--landmarks", help="folder of scan landmark files (default: next to each scan; a scan "
                                       "without one is posed by coarse alignment)")
    p.add_argument("--no-landmarks", action="store_true", help="pose every scan by coarse alignment")
    p.add_argument("--model-landmarks", metavar="FILE",
                   help="landmarks of the model's mean (positions on it, or its vertex ids), named as the scans' "
                        "landmark files: they replace the model's own, e.g. for a Basel Face Model .h5, which has "
                        "none")
    p.add_argument("--write-landmarks", action="store_true",
                   help="write the model's landmarks as fitted onto each scan's surface to OUT/landmarks/<stem>.json "
                        "(those farther than 2%% of the model's size are left out), for correspond or build "
                        "--landmarks OUT/landmarks")
    p.add_argument("--landmarks-format", default=".json", choices=[e for e in LANDMARK_WRITE_EXTENSIONS if e != ".npy"],
                   help="the format of --write-landmarks' files (default .json; .pp opens in MeshLab, .fcsv and "
                        ".mrk.json in 3D Slicer; all are read back by correspond and build)")
    p.add_argument("--components", type=_number(int, 1, True), default=None, help="use the first K components")
    p.add_argument("--noise-std", type=_number(float, 0), default=None,
                   help="the model's mismatch with a scan along the normal, model units (default 0.4%% of the "
                        "model's size, its mean's bounding-box diagonal: 1.05 mm on the SFM; about 3 mm for a "
                        "model from ~1.7 mm correspondences, see fit_scan)")
    p.add_argument("--max-iter", type=_number(int, 1, True), default=30, help="fit iterations at most (default 30)")
    p.add_argument("--outlier-threshold", type=_number(float, 0, finite=False), default=None,
                   help="reject matches farther, model units (default 4%% of the model's size: 10.5 mm on the SFM)")
    p.add_argument("--device", default="cpu", help="torch device of the fit, e.g. cuda (default: cpu)")
    p.add_argument("--overwrite", action="store_true", help="redo scans already done")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _jobs_option(p)


_fit.configure = _fit_configure
command("fit", "fit a model to scans (complete or partial): pose, coefficients, the whole face and its "
               "uncertainty")(_fit)


def _demo(args) -> int:
    from pathlib import Path

    from .workflow import run_demo

    device = _device(args.device)                      # before any work
    jobs = _jobs(args)
    out = Path(args.out)
    run_demo(out, args.scans, args.resolution, args.face_resolution, args.seed, overwrite=args.overwrite,
             progress=not args.no_progress, device=device, jobs=jobs)
    print((out / "summary.txt").read_text())
    print(f"wrote {out / 'model.pt'}, {out / 'metrics.json'}, {out / 'summary.txt'}, {out / 'figures'}/")
    return 0


def _demo_configure(p):
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--scans", type=_number(int, 3, True), default=20, help="number of simulated scans (3 or more)")
    p.add_argument("--resolution", type=_number(int, 1, True), default=320,
                   help="scanner rays per 360 degrees and rows")
    p.add_argument("--face-resolution", type=_number(int, 19, True), default=96,
                   help="procedural face grid columns (19 or more)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated faces and scans")
    p.add_argument("--overwrite", action="store_true", help="redo finished stages")
    p.add_argument("--device", default="cpu", help="torch device of the correspondence, e.g. cuda (default: cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _jobs_option(p)


_demo.configure = _demo_configure
command("demo", "the main job on embedded data: simulate, clean, correspond, build and evaluate a model")(_demo)


def _build(args) -> int:
    from functools import partial
    from pathlib import Path

    from ._batch import mesh_files, refuse_inputs_in, require_landmark_file, unique_stems
    from .io import load_landmarks, load_mesh
    from .io.meshes import check_mesh_file
    from .workflow import REFERENCE_RULES, BuildOptions, build_model

    folder = Path(args.scans)
    files = unique_stems(mesh_files(folder))
    device = _device(args.device)                      # before any work
    crop = _crop_steps(args)
    if args.no_clean and crop["crop_radius"] is not None:
        raise TorchmorphError("--crop-radius crops as the scans are cleaned: drop --no-clean, or crop them first "
                              "(torchmorph clean --crop-radius)")
    jobs = _jobs(args)
    lm_dir = _landmark_folder(args)
    # the build's cleaned copies go to OUT/cleaned, its correspondences to OUT/correspondence
    for sub in ("cleaned", "correspondence"):
        refuse_inputs_in(Path(args.out) / sub, {folder: "scans (--scans)", lm_dir: "landmark files (--landmarks)"})
    meshes, lms, kept, skipped = [], [], [], {}
    for p in files:            # a scan without landmarks, empty or too big is reported and left out now
        try:
            check_mesh_file(p)
            lf = require_landmark_file(p, lm_dir)
            lm = load_landmarks(lf, mesh=partial(load_mesh, p))     # the mesh read only for vertex ids
            check_spread(lm.points, str(lf))
        except (TorchmorphError, OSError) as e:
            skipped[scan_stem(p)] = f"{type(e).__name__}: {e}"
            print(f"skipped {scan_stem(p)}: {skipped[scan_stem(p)]}", file=sys.stderr)
            continue
        meshes.append(partial(load_mesh, p))            # read when it is cleaned, one scan at a time
        lms.append(lm)
        kept.append(p)
    if len(kept) < 3:
        raise MissingFileError(folder, message=f"a model needs at least 3 readable scans with landmark files, found "
                                               f"{len(kept)} of {len(files)}")
    files = kept
    ref = args.reference or "fewest_vertices"       # a rule, or a scan's stem (build_model keeps it by name)
    stems = [scan_stem(p) for p in files]
    if ref in REFERENCE_RULES and ref in stems:
        raise TorchmorphError(f"--reference {ref}: both a rule and the name of the scan {files[stems.index(ref)]}; "
                              f"rename that file")
    if ref not in REFERENCE_RULES and ref not in stems:
        why = " (its landmark file is missing, or it could not be read)" if ref in skipped else ""
        raise MissingFileError(ref, message=f"--reference: not among the {len(stems)} scans with landmark files "
                                            f"in {folder}{why}")
    opts = BuildOptions(clean=not args.no_clean, reference=ref, clean_steps=crop if crop["crop_radius"] else {},
                        refine=not args.no_refine,
                        n_components=args.components, overwrite=args.overwrite, device=str(device),
                        jobs=jobs, keep_size_outliers=args.keep_size_outliers,
                        control_points=args.control_points)
    build_model(stems, meshes, lms, Path(args.out), opts, progress=not args.no_progress,
                skipped=skipped)
    print((Path(args.out) / "summary.txt").read_text())
    return 0


def _components(text):
    """``--components``: a count (an integer of at least 1) or a variance fraction in (0, 1)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if 0 < v < 1:
        return v
    if math.isfinite(v) and v >= 1 and v == int(v):
        return int(v)
    raise argparse.ArgumentTypeError(f"must be a number of components (1, 2, ...) or a variance fraction in (0, 1), "
                                     f"got {text}")


def _control_points(text):
    """``--control-points`` as :func:`~torchmorph.workflow.parse_control_points` reads it."""
    from .workflow import parse_control_points

    try:
        return parse_control_points(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _control_points_option(p, note: str = "") -> None:
    p.add_argument("--control-points", type=_control_points, default=None,
                   help="the landmarks the correspondence uses: ibug23 (the paper's ~23 of an iBUG-68 file), "
                        "ibug68-inner (all but the jaw contour between the jaw ends), or names / 0-based rows, "
                        f"comma-separated (default: all{note})")


def _build_configure(p):
    p.add_argument("--scans", required=True, help="folder of scans with landmark files (same stems)")
    p.add_argument("--landmarks", help="folder of landmark files (default: next to the scans)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--reference", default=None,
                   help="reference scan stem, or fewest_vertices (the paper's rule, the default) / medoid")
    p.add_argument("--components", type=_components, default=0.98,
                   help="number of components, or a variance fraction below 1 (default 0.98)")
    p.add_argument("--no-clean", action="store_true", help="use the scans as they are (cleaned already)")
    _crop_options(p)
    p.add_argument("--no-refine", action="store_true", help="the paper's landmark TPS only")
    _control_points_option(p, "; the model keeps all the reference's landmarks")
    p.add_argument("--keep-size-outliers", action="store_true",
                   help="keep scans whose landmarks span over twice (or under half) the median scan's (default: "
                        "left out as scans in other units)")
    p.add_argument("--device", default="cpu", help="torch device of the correspondence, e.g. cuda (default: cpu)")
    p.add_argument("--overwrite", action="store_true", help="redo every stage (default: reuse finished ones made "
                                                            "from the same scans and options)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _jobs_option(p)


_build.configure = _build_configure
command("build", "build and evaluate a model from a folder of landmarked scans")(_build)


def _model(args) -> int:
    from pathlib import Path

    from .workflow import BuildOptions, model_from_folder

    folder, out = Path(args.correspondences), Path(args.out)
    opts = BuildOptions(n_components=args.components, keep_size_outliers=args.keep_size_outliers)
    model_from_folder(folder, out, opts, reference=args.reference, reference_landmarks=args.reference_landmarks,
                      log=lambda line: print(line, file=sys.stderr))
    print((out / "summary.txt").read_text())
    return 0


def _model_configure(p):
    p.add_argument("--correspondences", required=True,
                   help="output folder of `torchmorph correspond` (its summary.json and per-scan .npz files)")
    p.add_argument("--out", required=True, help="output folder (model.pt, metrics.json, summary.txt, figures/)")
    p.add_argument("--components", type=_components, default=0.98,
                   help="number of components, or a variance fraction below 1 (default 0.98)")
    p.add_argument("--reference", help="the reference mesh (default: the file the summary names)")
    p.add_argument("--reference-landmarks", help="its landmarks (default: the file the summary names, or same "
                                                 "stem next to --reference)")
    p.add_argument("--keep-size-outliers", action="store_true",
                   help="keep scans over twice (or under half) the median scan's size (default: left out as scans "
                        "in other units)")


_model.configure = _model_configure
command("model", "build and evaluate a model from the correspondences of `torchmorph correspond`")(_model)


def _run(args) -> int:
    from .config import load_config
    from .runs import run_config

    cfg = load_config(args.config, args.overrides)          # validated before any work
    run_config(cfg, resume=args.resume, progress=not args.no_progress)
    return 0


def _run_configure(p):
    p.add_argument("config", help="YAML config (merged over base.yaml in its folder)")
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. demo.scans=8 seed=1")
    p.add_argument("--resume", action="store_true", help="continue the newest unfinished run of this name")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


_run.configure = _run_configure
command("run", "run an experiment from a config file (runs/<name>/<timestamp>/)")(_run)
