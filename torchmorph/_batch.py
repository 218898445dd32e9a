"""Resumable batch jobs for the CLI: progress bar, skip what is done, report failures, go on."""
from __future__ import annotations

import json
import sys
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from .errors import FileFormatError, TorchmorphError
from .io import LANDMARK_EXTENSIONS, MESH_EXTENSIONS


@dataclass
class BatchSummary:
    done: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    failed: list = field(default_factory=list)   # (item, error type name, error text)

    def failure_records(self) -> list:
        """The failures as JSON-ready records: ``{"file", "error", "message"}``."""
        return [{"file": str(item), "error": kind, "message": text} for item, kind, text in self.failed]

    def failure_lines(self) -> list:
        """One line per failure, naming the item first unless the message already does."""
        return [f"{kind}: {text}" if str(item) in text else f"{item}: {kind}: {text}"
                for item, kind, text in self.failed]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def run_batch(items: Iterable, work: Callable, is_done: Callable, *, desc: str, verbose_errors: bool = False,
              progress: bool = True) -> BatchSummary:
    """Run ``work(item)`` for each item not ``is_done(item)``; a failing item is reported and skipped."""
    from tqdm import tqdm

    items = list(items)
    summary = BatchSummary()
    bar = tqdm(items, desc=desc, unit="file", disable=not progress, file=sys.stderr)
    for item in bar:
        if is_done(item):
            summary.skipped.append(item)
            continue
        try:
            work(item)
            summary.done.append(item)
        except (TorchmorphError, OSError, ValueError, RuntimeError, MemoryError) as e:
            summary.failed.append((item, type(e).__name__, str(e)))
            tqdm.write(f"failed: {summary.failure_lines()[-1]}", file=sys.stderr)
            if verbose_errors:
                traceback.print_exc()
    bar.close()
    print(f"{desc}: {len(summary.done)} done, {len(summary.skipped)} already done (skipped), "
          f"{len(summary.failed)} failed", file=sys.stderr)
    for line in summary.failure_lines():
        print(f"  failed: {line}", file=sys.stderr)
    return summary


def mesh_files(folder: Path) -> list:
    """The mesh files (:data:`~torchmorph.io.MESH_EXTENSIONS`) in ``folder``, sorted by name.

    Raises:
        MissingFileError: no such folder, or none of its files is a mesh (naming what it holds).
    """
    from .errors import MissingFileError

    folder = Path(folder)
    if not folder.exists():
        raise MissingFileError(folder, "folder of scans")
    if not folder.is_dir():
        raise MissingFileError(folder, message="is a file, not a folder of scans")
    entries = list(folder.iterdir())
    files = sorted(p for p in entries if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
    if not files:
        held = sorted({p.suffix.lower() or p.name for p in entries})
        raise MissingFileError(folder, message=f"no mesh file ({' '.join(MESH_EXTENSIONS)}) in this folder "
                                               f"({'it holds only ' + ', '.join(held[:8]) if held else 'it is empty'})")
    return files


def scan_inputs(paths: Iterable) -> list:
    """The mesh files a batch command works on: a folder among ``paths`` gives its mesh files
    (:func:`mesh_files`), a file stays as given; a path given twice counts once.

    Raises:
        MissingFileError: a folder without mesh files. TorchmorphError: two scans of one stem
            (:func:`unique_stems`).
    """
    files: list = []
    for p in map(Path, paths):
        files += mesh_files(p) if p.is_dir() else [p]
    return unique_stems(files)


def unique_stems(files: Sequence[Path]) -> list:
    """``files`` without repeats, or a :class:`~torchmorph.errors.TorchmorphError` naming two
    files of one stem (``a/face.ply`` and ``b/face.ply``, or ``face.ply`` and ``face.obj``): the
    outputs are named by stem, so the second would overwrite the first's."""
    seen: dict = {}
    for p in files:
        other = seen.setdefault(p.stem, p)
        if other != p:
            raise TorchmorphError(f"{other} and {p}: two scans named {p.stem!r}; their outputs, named by stem, would "
                                  f"overwrite each other (rename one)")
    return list(dict.fromkeys(files))


def find_landmark_file(mesh_path: Path, folder: Optional[Path] = None) -> Optional[Path]:
    """The landmark file of ``mesh_path``: same stem, any landmark extension, next to it or in
    ``folder`` (``<stem>_landmarks.<ext>`` is accepted too)."""
    where = [folder] if folder is not None else [mesh_path.parent]
    for d in where:
        for stem in (mesh_path.stem, mesh_path.stem + "_landmarks"):
            for ext in LANDMARK_EXTENSIONS:
                p = d / (stem + ext)
                if p.is_file() and p != mesh_path:
                    return p
    return None


def require_landmark_file(mesh_path: Path, folder: Optional[Path] = None) -> Path:
    """:func:`find_landmark_file`, or a :class:`~torchmorph.errors.MissingFileError` naming
    where it was looked for."""
    found = find_landmark_file(mesh_path, folder)
    if found is None:
        from .errors import MissingFileError

        d = folder if folder is not None else mesh_path.parent
        raise MissingFileError(d / f"{mesh_path.stem}.* (or {mesh_path.stem}_landmarks.*)",
                               message=f"landmark file of {mesh_path} does not exist (a model with landmarks can "
                                       f"place them: torchmorph fit --write-landmarks)")
    return found


@contextmanager
def reported_warnings(source, category):
    """Warnings of ``category`` raised inside the block, written as one ``warning: SOURCE:
    message`` line each to stderr (beside a progress bar); the others pass through. Yields the
    list that holds the messages once the block ends."""
    from tqdm import tqdm

    from ._checks import caught_warnings

    messages: list = []
    with caught_warnings(category) as caught:
        yield messages
    for w in caught:
        messages.append(str(w.message))
        tqdm.write(f"warning: {source}: {w.message}", file=sys.stderr)


def fingerprint(*parts) -> str:
    """A short sha1 of tensors and JSON-like values: what a cached result was made from."""
    import hashlib
    import json

    import torch

    h = hashlib.sha1()
    for p in parts:
        if isinstance(p, torch.Tensor):
            h.update(str((p.dtype, tuple(p.shape))).encode())
            h.update(p.detach().cpu().contiguous().numpy().tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:20]


def input_stamp(files, options: dict, digests: Optional[dict] = None) -> str:
    """Fingerprint of what a batch item's output is made from: its input files (path and a
    sha1 of the content; None for an absent one) and the options. An item is done only under
    the same stamp, so a rerun with other options or a changed file redoes it (a file rewritten
    with the same content, touched or copied over itself, does not; a file moved elsewhere does,
    its path being part of the stamp; hashing a 600k-vertex PLY takes about 0.03 s).
    ``digests``: optional dict (path -> sha1) that one command run shares, so that it hashes
    each file once (the reference is in every scan's stamp)."""
    import hashlib

    rec = []
    for f in files:
        if f is None:
            rec.append(None)
            continue
        path = Path(f).resolve()
        digest = None if digests is None else digests.get(str(path))
        if digest is None and path.is_file():
            h = hashlib.sha1()
            with open(path, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
            digest = h.hexdigest()
            if digests is not None:
                digests[str(path)] = digest
        rec.append([str(path), digest])
    return fingerprint(rec, options)


def recorded_done(records: dict, stem: str, output: Path, stamp: str) -> bool:
    """``output`` exists and ``records[stem]`` (a summary's per-scan entry) holds ``stamp``."""
    return output.is_file() and records.get(stem, {}).get("stamp") == stamp


def run_recorded(items: Iterable, work: Callable, *, out: Path, inputs_of: Callable, options: dict, header: dict,
                 overwrite: bool, progress: bool, desc: str, finish: Optional[Callable] = None) -> int:
    """:func:`run_batch` over scan files, resumable through ``out/summary.json``.

    ``work(path)`` writes ``out/<stem>.npz`` (and whatever else) and returns the scan's record;
    the record, stamped with :func:`input_stamp` of ``inputs_of(path)`` and ``options``, goes
    into the summary, which is rewritten (atomically) after every scan. A scan whose npz exists
    and whose recorded stamp matches is skipped unless ``overwrite``. ``header`` updates the
    summary's top level; ``finish(summary)`` adds totals before the last write.

    Returns:
        The exit code: 1 if any scan failed, else 0.

    Raises:
        FileFormatError: an existing ``summary.json`` is not a JSON object with ``"scans"``.
    """
    from .io import atomic_write_text

    path = out / "summary.json"
    summary = {"scans": {}}
    if path.is_file():
        try:
            summary = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise FileFormatError(path, f"is not a summary this command wrote ({e}); delete it to start over") from e
        if not isinstance(summary, dict) or not isinstance(summary.get("scans"), dict):
            raise FileFormatError(path, 'is not a summary this command wrote (no "scans" object); '
                                        'delete it to start over')
    summary.update(header)
    digests: dict = {}                      # file -> sha1, hashed once in this run

    def stamp(p: Path) -> str:
        return input_stamp(inputs_of(p), options, digests)

    def record(p: Path) -> None:
        summary["scans"][p.stem] = dict(work(p), stamp=stamp(p))
        atomic_write_text(path, json.dumps(summary, indent=1))

    res = run_batch(items, record, lambda p: not overwrite and recorded_done(summary["scans"], p.stem,
                                                                             out / f"{p.stem}.npz", stamp(p)),
                    desc=desc, progress=progress)
    summary["failed"] = res.failure_records()
    if finish is not None:
        finish(summary)
    atomic_write_text(path, json.dumps(summary, indent=1))
    return res.exit_code
