"""Shared helpers for the benchmark scripts (timing, peak memory, data location)."""
from __future__ import annotations

import os
import resource
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    """$TORCHMORPH_DATA, else ../shared/data beside the repository."""
    return Path(os.environ.get("TORCHMORPH_DATA", REPO.parent / "shared" / "data"))


def require_data() -> Path:
    d = data_dir()
    if not (d / "sfm" / "sfm_shape_3448.npz").is_file():
        sys.exit(f"shared face data not found at {d}; set TORCHMORPH_DATA to its folder")
    return d


def truth_model(sfm, faces: int = 100, components: int = 60):
    """``(subdivision, model)``: a PCA model of ``faces`` SFM faces at their true vertices (the
    SFM topology subdivided once; seeds 1000 + j, which no test face uses), ``components`` modes."""
    import torch

    from torchmorph.evaluate.correspondence import sfm_reference
    from torchmorph.model import fit_pca

    sub, _, _ = sfm_reference(sfm, levels=1)
    shapes = torch.stack([sub(sfm.sample(1, seed=1000 + j)[0]) for j in range(faces)])
    return sub, fit_pca(shapes, sub.faces, n_components=components, align="gpa")


def best_time(fn, repeat: int = 5, warmup: int = 1) -> float:
    """Best wall time of ``repeat`` calls, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


class PeakMemory:
    """Peak resident memory above the level at entry, sampled every millisecond (bytes)."""

    def __enter__(self):
        self.base = _rss_bytes()
        self.peak = self.base
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.001)

    def __exit__(self, *exc):
        self._stop = True
        self._t.join()
        self.peak = max(self.peak, _rss_bytes())
        self.extra = self.peak - self.base


def mb(x: float) -> str:
    return f"{x / 2**20:.1f} MB"
