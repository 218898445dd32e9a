"""The CLI sub-commands (registered into :mod:`torchmorph.cli`)."""
from __future__ import annotations

import json

from .cli import command


def _info(args) -> int:
    import torch

    from .io import load_landmarks, load_mesh

    mesh = load_mesh(args.mesh)
    out = {"file": str(args.mesh), "vertices": mesh.num_vertices, "faces": mesh.num_faces,
           "bbox_diagonal": mesh.bounding_box_diagonal(),
           "bbox_min": mesh.vertices.min(0).values.tolist(), "bbox_max": mesh.vertices.max(0).values.tolist()}
    if args.landmarks:
        lm = load_landmarks(args.landmarks, mesh=mesh)
        out["landmarks"] = len(lm)
        out["landmark_names"] = list(lm.names) if lm.names else None
    out["torch"] = torch.__version__
    print(json.dumps(out, indent=1))
    return 0


_info.configure = lambda p: (p.add_argument("mesh", help="mesh file (.obj .ply .stl .off)"),
                             p.add_argument("--landmarks", help="landmark file"))
command("info", "print vertex/face counts and the bounding box of a mesh (and its landmarks)")(_info)
