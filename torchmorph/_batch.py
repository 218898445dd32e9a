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
from .io.meshes import is_mesh_name, scan_stem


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


#: What a batch records as an item's failure before going on to the next (anything else is a
#: bug and stops the batch).
ITEM_ERRORS = (TorchmorphError, OSError, ValueError, RuntimeError, MemoryError)


class BatchJob:
    """A batch command's work on one item, in this process or in worker processes (``jobs > 1``).

    A subclass keeps its options in ``self.args`` (picklable: an ``argparse.Namespace``, a dict), builds
    what it works with in :meth:`setup` (a loaded model, a prepared reference) and works in
    :meth:`__call__`. It travels to a worker as its arguments alone, and each worker runs
    :meth:`setup` once of its own; in this process :meth:`setup` runs on construction, so that
    a bad model or reference stops the command before any work.
    """

    def __init__(self, args):
        self.args = args
        self.setup()

    def setup(self) -> None:
        """Build the state :meth:`__call__` needs from ``self.args``."""

    def __call__(self, item):
        raise NotImplementedError

    def outputs(self, item) -> list:
        """The files :meth:`__call__` writes for ``item`` (where a failed rerun finds those of an
        earlier run, made from other input, :func:`run_recorded` sets them aside)."""
        return []

    def __getstate__(self):
        return {"args": self.args}

    def __setstate__(self, state):
        self.args = state["args"]
        self.setup()


def run_batch(items: Iterable, work: Callable, is_done: Callable, *, desc: str, verbose_errors: bool = False,
              progress: bool = True, jobs: int = 1, on_done: Optional[Callable] = None,
              on_failed: Optional[Callable] = None) -> BatchSummary:
    """Run ``work(item)`` for each item not ``is_done(item)``; a failing item (:data:`ITEM_ERRORS`)
    is reported and skipped. ``on_done(item, result)`` runs here, in this process, after each
    item's work (an error it raises fails that item too); ``on_failed(item)`` after an item's
    failure, returning a note for its message ("" for none).

    ``jobs > 1``: the items run in that many worker processes (spawned, each with its share of
    this process's torch threads, ``torch.get_num_threads() // jobs`` and at least 1: by default
    the cores, shared), one item at a time each, and ``work`` must be a :class:`BatchJob`.
    A worker that dies (killed by the system, e.g. out of memory) loses only the item it was
    running: that item runs again alone, in a fresh worker, after the others, and fails
    (``WorkerDied``) only where that worker dies too. Interrupted (``KeyboardInterrupt``), the
    workers are stopped: their unfinished files are removed (:func:`~torchmorph.io.atomic_path`)
    and the items already done stay done.
    """
    from tqdm import tqdm

    items = list(items)
    summary = BatchSummary()
    bar = tqdm(total=len(items), desc=desc, unit="file", disable=not progress, file=sys.stderr)
    todo = []
    for item in items:
        if is_done(item):
            summary.skipped.append(item)
            bar.update()
        else:
            todo.append(item)

    def failed(item, kind: str, text: str, tb: Optional[str] = None) -> None:
        try:
            text += on_failed(item) if on_failed is not None else ""
        except ITEM_ERRORS as e:                   # e.g. its input is gone: the failure says so already
            text += f" (its earlier outputs were not checked: {type(e).__name__}: {e})"
        summary.failed.append((item, kind, text))
        tqdm.write(f"failed: {summary.failure_lines()[-1]}", file=sys.stderr)
        if verbose_errors and tb:
            print(tb, file=sys.stderr)

    def finished(item, outcome: tuple) -> None:
        """Record one item's outcome: ``("ok", result)`` or ``("failed", kind, text, traceback)``."""
        if outcome[0] == "ok":
            try:
                if on_done is not None:
                    on_done(item, outcome[1])
                summary.done.append(item)
            except ITEM_ERRORS as e:
                failed(item, type(e).__name__, str(e), traceback.format_exc())
        else:
            failed(item, *outcome[1:])
        bar.update()

    if jobs > 1 and len(todo) > 1:
        _run_in_workers(todo, work, jobs, finished)
    else:
        for item in todo:
            finished(item, _outcome(work, item))
    bar.close()
    print(f"{desc}: {len(summary.done)} done, {len(summary.skipped)} already done (skipped), "
          f"{len(summary.failed)} failed", file=sys.stderr)
    for line in summary.failure_lines():
        print(f"  failed: {line}", file=sys.stderr)
    return summary


def map_items(job: BatchJob, items: Sequence, jobs: int, on_result: Callable, label: Callable = str) -> None:
    """``on_result(item, job(item))`` for each item, in the order they finish: here (``jobs <=
    1``: an error stops it, as a plain loop would) or in ``jobs`` worker processes (see
    :func:`run_batch`), where an error in ``job`` stops it as a
    :class:`~torchmorph.errors.TorchmorphError` naming ``label(item)``, the error type and its
    message (a worker that dies twice on an item too)."""
    if jobs <= 1 or len(items) <= 1:
        for item in items:
            on_result(item, job(item))
        return

    def finished(item, outcome: tuple) -> None:
        if outcome[0] != "ok":
            raise TorchmorphError(f"{label(item)}: {outcome[1]}: {outcome[2]}")
        on_result(item, outcome[1])

    _run_in_workers(items, job, jobs, finished)


def _outcome(work: Callable, item) -> tuple:
    """``("ok", work(item))``, or ``("failed", error type name, message, traceback)`` for the
    errors a batch goes on after (:data:`ITEM_ERRORS`)."""
    try:
        return ("ok", work(item))
    except ITEM_ERRORS as e:
        return ("failed", type(e).__name__, str(e), traceback.format_exc())


#: Whether this worker process is working on an item now (see :func:`_worker_main`).
_WORKER = {"busy": False}


def _worker_main(conn, payload: bytes, threads: int) -> None:
    """A worker process: items from ``conn`` (None: stop), each item's outcome back on it.

    It says ``("ready",)`` first, once started. Ctrl-C (SIGINT, sent to the whole process group)
    is the parent's to handle. SIGTERM, the parent's stop, interrupts the item being worked on as
    Ctrl-C would (its temporary files are removed on the way out) and ends an idle worker. The job
    is unpickled, its setup run, on the first item: a setup error is that item's failure."""
    import os
    import pickle
    import signal

    import torch

    def stop(signum, frame):
        if _WORKER["busy"]:
            raise KeyboardInterrupt
        os._exit(130)

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, stop)
    torch.set_num_threads(threads)
    conn.send(("ready",))
    job = None
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):                 # the parent is gone
            return
        if item is None:
            return
        _WORKER["busy"] = True
        try:
            if job is None:
                try:
                    job = pickle.loads(payload)
                except ITEM_ERRORS as e:
                    conn.send(("failed", type(e).__name__, str(e), traceback.format_exc()))
                    continue
            outcome = _outcome(job, item)
        except KeyboardInterrupt:
            conn.send(("interrupted",))
            return
        finally:
            _WORKER["busy"] = False
        try:
            conn.send(outcome)
        except (pickle.PicklingError, TypeError, AttributeError) as e:     # a result that cannot travel back
            conn.send(("failed", type(e).__name__, f"its result could not be sent back from the worker: {e}", None))


class _Worker:
    """One spawned worker process, its own pipe (a worker killed mid-item leaves no shared lock
    held, so the others go on) and the item it is working on."""

    def __init__(self, ctx, payload: bytes, threads: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, payload, threads), daemon=True)
        self.proc.start()
        child.close()
        self.item = None
        self.ready = False

    def give(self, item) -> None:
        self.item = item
        self.conn.send(item)

    def receive(self):
        """The next message, or None where the process died without one."""
        try:
            if self.conn.poll():
                return self.conn.recv()
        except (EOFError, OSError):
            pass
        return None


def _run_in_workers(todo: list, job: BatchJob, jobs: int, finished: Callable) -> None:
    """:func:`run_batch`'s items in worker processes; ``finished(item, outcome)`` per item
    (``todo`` itself is left as it is)."""
    import pickle

    import torch

    if not isinstance(job, BatchJob):
        raise TypeError("work in worker processes (jobs > 1) must be a BatchJob (it is sent to them)")
    payload = pickle.dumps(job)
    threads = max(1, torch.get_num_threads() // jobs)         # this process's threads, shared among them
    lost = _pool_round(list(todo), payload, jobs, threads, finished)
    for item in lost:                        # again, alone: the system may have killed its worker for another's memory
        if _pool_round([item], payload, 1, threads, finished):
            finished(item, ("failed", "WorkerDied", f"{item}: the worker process running it died (killed by the "
                                                    f"system: out of memory?); rerun it with fewer --jobs", None))


def _pool_round(queue: list, payload: bytes, width: int, threads: int, finished: Callable) -> list:
    """Run the items of ``queue`` in ``width`` worker processes, one item at a time each; returns
    the items whose worker died while running them (they are not ``finished``; a dead worker is
    replaced). Interrupted, the workers are stopped (see :func:`_worker_main`) before it goes on.

    Raises:
        TorchmorphError: a worker process could not start (its error is on stderr)."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    workers = [_Worker(ctx, payload, threads) for _ in range(min(width, len(queue)))]
    lost: list = []
    try:
        while True:
            for k, w in enumerate(workers):
                if w.item is None and queue:
                    try:
                        w.give(queue[0])
                    except OSError:                       # died between items (its pipe is closed): a new one
                        w.proc.kill()
                        w.proc.join()
                        w = workers[k] = _Worker(ctx, payload, threads)
                        w.give(queue[0])
                    queue.pop(0)
            busy = [w for w in workers if w.item is not None]
            if not busy:
                break
            ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
            for w in workers:
                if w.item is None or not ({w.conn, w.proc.sentinel} & ready):
                    continue
                msg = w.receive()
                if msg is None:                           # died: its item is lost (a new worker starts for the next)
                    if not w.ready:
                        w.proc.join()
                        code = w.proc.exitcode
                        raise TorchmorphError(
                            f"a worker process was killed while it started (signal {-code}: out of memory?); "
                            f"use fewer --jobs" if code is not None and code < 0 else
                            f"a worker process could not start (exit code {code}; its error is above). A Python "
                            f"script that runs batches with jobs > 1 must guard its work with if __name__ == "
                            f"'__main__': (worker processes import the script)")
                    lost.append(w.item)
                    w.item = None
                    w.proc.join()
                elif msg[0] == "ready":
                    w.ready = True
                else:
                    item, w.item = w.item, None
                    finished(item, msg)
    except BaseException:                            # interrupted, or a failed start: stop every worker
        _stop(workers)
        raise
    for w in workers:
        try:
            w.conn.send(None)
        except OSError:
            pass
    for w in workers:
        w.proc.join()
    return lost


def _stop(workers: list, grace: float = 30.0) -> None:
    """Stop the workers now: SIGTERM (an item under way is interrupted, its temporary files
    removed), then, after ``grace`` seconds (a long call in C code holds a signal), SIGKILL."""
    import time

    for w in workers:
        if w.proc.is_alive():
            w.proc.terminate()
    end = time.monotonic() + grace
    for w in workers:
        w.proc.join(max(0.0, end - time.monotonic()))
        if w.proc.is_alive():
            w.proc.kill()
            w.proc.join()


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
    files = sorted(p for p in entries if p.is_file() and is_mesh_name(p))
    if not files:
        held = sorted({p.suffix.lower() or p.name for p in entries})
        raise MissingFileError(folder, message=f"no mesh file ({' '.join(MESH_EXTENSIONS)}, or one of them .gz) in this folder "
                                               f"({'it holds only ' + ', '.join(held[:8]) if held else 'it is empty'})")
    return files


def scan_inputs(paths: Iterable) -> list:
    """The mesh files a batch command works on: a folder among ``paths`` gives its mesh files
    (:func:`mesh_files`), a mesh file stays as given (one that is missing or unreadable fails as
    its scan); a path given twice counts once.

    Raises:
        MissingFileError: a folder without mesh files, a path without a mesh extension that does
            not exist (a folder mistyped), or a file that is not a mesh. TorchmorphError: two
            scans of one stem (:func:`unique_stems`).
    """
    from .errors import MissingFileError

    files: list = []
    for p in map(Path, paths):
        if p.is_dir() or (not p.exists() and not is_mesh_name(p)):
            files += mesh_files(p)                     # (a missing folder: an error naming it)
        elif not is_mesh_name(p):
            raise MissingFileError(p, message=f"is a file, not a folder of scans nor a mesh file "
                                              f"({' '.join(MESH_EXTENSIONS)}, or one of them .gz)")
        else:
            files.append(p)
    return unique_stems(files)


def unique_stems(files: Sequence[Path]) -> list:
    """``files`` without repeats, or a :class:`~torchmorph.errors.TorchmorphError` naming two
    files of one stem (``a/face.ply`` and ``b/face.ply``, or ``face.ply`` and ``face.obj``): the
    outputs are named by stem, so the second would overwrite the first's."""
    seen: dict = {}
    for p in files:
        other = seen.setdefault(scan_stem(p), p)
        if other != p:
            raise TorchmorphError(f"{other} and {p}: two scans named {scan_stem(p)!r}; their outputs, named by stem, would "
                                  f"overwrite each other (rename one)")
    return list(dict.fromkeys(files))


def refuse_inputs_in(out: Path, folders: dict) -> None:
    """Stop before any work where the folder a command writes ``out`` is one it reads: a
    :class:`~torchmorph.errors.TorchmorphError` naming it. ``folders``: what it reads, ``{folder:
    what is there}`` (e.g. the scans' folders and their landmark files' folder). Outputs, named by
    the scans' stems, would overwrite those files (``clean raw --out raw`` would replace each raw
    PLY scan by its cleaned copy) or be read as inputs by the next run."""
    out_r = Path(out).resolve()
    for folder, what in folders.items():
        if folder is not None and Path(folder).resolve() == out_r:
            raise TorchmorphError(f"{out}: the command writes its outputs there, and it is the folder of the {what}; "
                                  f"the outputs, named by the scans' stems, would overwrite them or be read as inputs "
                                  f"next time (choose another --out)")


def find_landmark_file(mesh_path: Path, folder: Optional[Path] = None) -> Optional[Path]:
    """The landmark file of ``mesh_path``: same stem, any landmark extension, next to it or in
    ``folder`` (``<stem>_landmarks.<ext>`` is accepted too)."""
    where = [folder] if folder is not None else [mesh_path.parent]
    for d in where:
        for stem in (scan_stem(mesh_path), scan_stem(mesh_path) + "_landmarks"):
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
        stem = scan_stem(mesh_path)
        raise MissingFileError(d / f"{stem}.* (or {stem}_landmarks.*)",
                               message=f"landmark file of {mesh_path} does not exist (a model with landmarks can "
                                       f"place them: torchmorph fit --write-landmarks)")
    return found


@contextmanager
def reported_warnings(source, category):
    """Warnings of ``category`` raised inside the block, written as one ``warning: SOURCE:
    message`` line each to stderr (beside a progress bar); the others pass through. Yields the
    list that holds the messages once the block ends."""
    from ._checks import caught_warnings

    messages: list = []
    with caught_warnings(category) as caught:
        yield messages
    for w in caught:
        messages.append(str(w.message))
        warning_line(source, str(w.message))


def warning_line(source, message: str) -> None:
    """One ``warning: SOURCE: message`` line on stderr, beside a progress bar."""
    from tqdm import tqdm

    tqdm.write(f"warning: {source}: {message}", file=sys.stderr)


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


def topology(num_vertices: int, faces, of: str) -> dict:
    """The summary's record of the topology a batch writes its outputs in (``of``: the reference's,
    the model's): vertex and face counts and a fingerprint of the faces (``faces`` None: none)."""
    return {"of": of, "vertices": int(num_vertices), "faces": 0 if faces is None else int(faces.shape[0]),
            "fingerprint": fingerprint(int(num_vertices), faces)}


def input_stamp(files, options: dict, digests: Optional[dict] = None) -> str:
    """Fingerprint of what a batch item's output is made from: its input files (path and a
    sha1 of the content; None for an absent one) and the options. An item is done only under
    the same stamp, so a rerun with other options or a changed file redoes it (a file rewritten
    with the same content, touched or copied over itself, does not; a file moved elsewhere does,
    its path being part of the stamp; hashing a 600k-vertex PLY takes about 0.03 s).
    ``digests``: optional dict (path -> sha1) that one command run shares, so that it hashes
    each file once (the reference is in every scan's stamp)."""
    rec = []
    for f in files:
        if f is None:
            rec.append(None)
            continue
        path = Path(f).resolve()
        digest = None if digests is None else digests.get(str(path))
        if digest is None and path.is_file():
            digest = file_sha1(path)
            if digests is not None:
                digests[str(path)] = digest
        rec.append([str(path), digest])
    return fingerprint(rec, options)


def file_sha1(path: Path) -> str:
    """The sha1 (hex) of a file's content, read in 1 MB blocks."""
    import hashlib

    h = hashlib.sha1()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recorded_done(records: dict, stem: str, output: Path, stamp: str) -> bool:
    """``output`` exists and ``records[stem]`` (a summary's per-scan entry) holds ``stamp``."""
    return output.is_file() and records.get(stem, {}).get("stamp") == stamp


def set_aside(files: Sequence[Path], out: Path) -> list:
    """Move ``files`` (under ``out``) into ``out/stale/`` (the same relative paths; an older file
    set aside there is replaced): the outputs of an earlier run of a scan that its rerun did not
    make, made from other input, kept but out of the way of the commands that read ``out``.
    Returns the paths moved, relative to ``out``."""
    import os

    moved = []
    for f in files:
        if f.is_file():
            rel = f.relative_to(out)
            (out / "stale" / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(f, out / "stale" / rel)
            moved.append(str(rel))
    return moved


def stale_note(moved: list, out: Path) -> str:
    """What a failure's message adds for the earlier outputs :func:`set_aside` moved ("" for none)."""
    return (f" (its outputs of an earlier run, made from other input or options, are moved to {out / 'stale'}: "
            f"{', '.join(moved)})" if moved else "")


@contextmanager
def exclusive(lock: Path, busy: Optional[Callable[[], Exception]] = None):
    """Hold an exclusive lock on the file ``lock`` (``fcntl.flock``; made where missing, left
    in place) until the block ends: waiting for another process's, or with ``busy``, raising
    ``busy()`` at once where another process holds it. Where ``fcntl`` is missing (Windows),
    no lock."""
    try:
        import fcntl
    except ImportError:                     # pragma: no cover - not POSIX
        yield
        return
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | (0 if busy is None else fcntl.LOCK_NB))
        except BlockingIOError:
            raise busy() from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_summary(path: Path) -> dict:
    """A batch command's summary as it is now: ``path`` (``summary.json``) with the records of its
    journal (``.summary.journal`` beside it, see :class:`SummaryFile`) applied; nothing written.

    Raises:
        FileFormatError: the file is not a JSON object with ``"scans"``.
    """
    data = {"scans": {}}
    journal = path.with_name(".summary.journal")
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise FileFormatError(path, f"is not a summary this command wrote ({e}); delete it to start "
                                        f"over") from e
        if not isinstance(data, dict) or not isinstance(data.get("scans"), dict):
            raise FileFormatError(path, 'is not a summary this command wrote (no "scans" object); '
                                        'delete it to start over')
    if path.is_file() and journal.is_file():            # without the file: a journal left from before
        for line in journal.read_bytes().split(b"\n"):
            try:
                op = json.loads(line)
            except ValueError:                  # empty, or cut short by a killed process
                continue
            if isinstance(op, dict) and isinstance(op.get("stem"), str):
                if op.get("record") is None:
                    data["scans"].pop(op["stem"], None)
                else:
                    data["scans"][op["stem"]] = op["record"]
    return data


class SummaryFile:
    """A batch command's ``out/summary.json``, shared with any other process writing into
    ``out`` at the same time (array jobs on a cluster, one scan each), under an exclusive lock
    (``out/.summary.lock``).

    A scan's record is one line appended to a journal (``out/.summary.journal``): constant
    work per scan however many records there are (rewriting the summary each time costs about
    300 ms at 10,000 records, held under the lock that every process waits for; a line 0.06 ms:
    ``experiments/bench_batch.py``). The journal is folded
    into ``summary.json`` (an atomic rewrite) when it reaches :data:`FOLD_SHARE` of the summary's
    size (at least :data:`FOLD_MIN_BYTES`), at :meth:`close` and when a batch is interrupted;
    reading applies it on top of the file, so records are never lost between folds, and a line
    cut short by a killed process is ignored. Folding twice is harmless (each line sets or drops
    one scan's record, in order). A journal without its summary (deleted to start over) is
    ignored.

    ``header`` updates the file's top level at every fold, ``header["command"]`` among it: the
    command that writes the file (one of another command is refused), and ``header["topology"]``
    where the outputs are in a mesh's topology (:func:`topology`; one in another is refused).
    Both are written when the file is opened, before any work.

    Raises:
        FileFormatError: the file is not a JSON object with ``"scans"``, or another command's.
    """

    #: The journal is folded into the summary once its size reaches this share of the summary's.
    FOLD_SHARE = 0.125
    #: ... and at least this many bytes (about 200 records).
    FOLD_MIN_BYTES = 64 * 1024

    def __init__(self, path: Path, header: dict):
        self.path, self.header = path, header
        self.journal, self.lock = path.with_name(".summary.journal"), path.with_name(".summary.lock")
        self._held = False
        self.data = self._read()
        was = self.data.get("command", header["command"])      # summaries before the key: any command's
        if was != header["command"]:
            raise FileFormatError(path, f"is the summary of `torchmorph {was}`, not of `{header['command']}`: their "
                                        f"outputs would mix; choose another --out")
        was, now = self.data.get("topology"), header.get("topology")
        if was is not None and now is not None and was != now:
            raise FileFormatError(path, f"its scans' outputs are in the topology of another {now['of']} ({was['vertices']} "
                                        f"vertices, {was['faces']} faces, fingerprint {was['fingerprint']}) than this "
                                        f"run's ({now['vertices']}, {now['faces']}, {now['fingerprint']}): they would "
                                        f"mix; choose another --out")
        if any(self.data.get(k) != v for k, v in header.items()):
            self.fold()                      # the command and topology on disk before any work

    def _read(self) -> dict:
        return read_summary(self.path)

    @contextmanager
    def _locked(self):
        if self._held:                          # already ours (flock would wait on itself)
            yield
            return
        with exclusive(self.lock):
            self._held = True
            try:
                yield
            finally:
                self._held = False

    def _fold_locked(self) -> None:
        from .io import atomic_write_text

        self.data.update(self.header)
        atomic_write_text(self.path, json.dumps(self.data, indent=1))
        self.journal.unlink(missing_ok=True)    # after the write: a kill between leaves lines folded twice

    @contextmanager
    def current(self):
        """The summary as it is now, read under the lock, which the block holds (to look up a
        record and :meth:`set` it accordingly, with no other process in between)."""
        with self._locked():
            self.data = self._read()
            yield self.data

    def set(self, stem: str, record: Optional[dict]) -> None:
        """Set scan ``stem``'s record (None: drop it): a line appended to the journal, which is
        folded into the file once it is large (see the class)."""
        import os

        line = json.dumps({"stem": stem, "record": record}).encode() + b"\n"
        with self._locked():
            with open(self.journal, "a+b") as f:
                f.seek(0, os.SEEK_END)
                if f.tell():
                    f.seek(-1, os.SEEK_END)
                    if f.read(1) != b"\n":     # a line cut short: end it, so this one reads
                        line = b"\n" + line
                f.write(line)
                size = f.tell()
            if record is None:
                self.data["scans"].pop(stem, None)
            else:
                self.data["scans"][stem] = record
            if size >= max(self.FOLD_MIN_BYTES, self.FOLD_SHARE * (self.path.stat().st_size if self.path.is_file()
                                                                   else 0)):
                self.data = self._read()
                self._fold_locked()

    @contextmanager
    def change(self):
        """The summary as it is now, to change in the block; written back (the journal folded
        into it) when it ends."""
        with self._locked():
            self.data = self._read()
            yield self.data
            self._fold_locked()

    def fold(self) -> None:
        """Write the journal's records into ``summary.json`` now."""
        with self.change():
            pass

    def close(self, res: BatchSummary, items: Sequence[Path], finish: Optional[Callable] = None) -> None:
        """The last write of a batch over ``items`` with outcome ``res``: under ``"failed"`` its
        failures and the earlier ones of scans neither done since nor tried in it (by stem:
        outputs are named by it), the scans listed in the order of ``items`` (others after);
        ``finish(summary)`` adds totals."""
        with self.change() as s:
            here = {scan_stem(p) for p in res.done + [f[0] for f in res.failed]}
            s["failed"] = [r for r in s.get("failed", []) if isinstance(r, dict) and scan_stem(str(r.get("file")))
                           not in here | set(s["scans"])] + res.failure_records()
            order = {scan_stem(p): i for i, p in enumerate(items)}
            scans = s["scans"]
            s["scans"] = {k: scans[k] for k in sorted(scans, key=lambda k: order.get(k, len(order)))}
            if finish is not None:
                finish(s)


def run_recorded(items: Iterable, work: Callable, *, out: Path, inputs_of: Callable, options: dict, header: dict,
                 overwrite: bool, progress: bool, desc: str, finish: Optional[Callable] = None, jobs: int = 1) -> int:
    """:func:`run_batch` over scan files, resumable through ``out/summary.json``.

    ``work`` (a :class:`BatchJob`) writes ``work.outputs(path)`` and returns the scan's record;
    the record, stamped with :func:`input_stamp` of ``inputs_of(path)`` and ``options`` and
    holding ``options`` too (as JSON), goes into the summary after every scan
    (:meth:`SummaryFile.set`). A scan
    whose first output exists and whose recorded stamp matches is skipped unless ``overwrite``.
    A scan that fails where its record holds another stamp (its input or the options changed)
    has the outputs of that earlier run moved into ``out/stale/`` (:func:`set_aside`) and its
    record dropped, so that nothing downstream takes them for this input's.
    ``header`` updates the summary's top level, with ``"command": desc`` (the command's name: a
    summary of another command in ``out`` stops it first); ``finish(summary)`` adds totals before the last
    write, which lists the scans in the order of ``items`` (worker processes, ``jobs > 1``,
    finish them in any order; scans of earlier runs that are not among ``items`` follow), and
    under ``"failed"`` this run's failures and the earlier ones of scans neither done since nor
    tried here. Several processes may write into one ``out`` at once (:class:`SummaryFile`).

    Returns:
        The exit code: 1 if any scan failed, else 0.

    Raises:
        FileFormatError: an existing ``summary.json`` is not a JSON object with ``"scans"``.
    """
    if not isinstance(work, BatchJob):
        raise TypeError("run_recorded's work must be a BatchJob (its outputs mark a scan done)")
    items = list(items)
    summary = SummaryFile(out / "summary.json", {"command": desc, **header})
    digests: dict = {}                      # file -> sha1, hashed once in this run

    def stamp(p: Path) -> str:
        return input_stamp(inputs_of(p), options, digests)

    recorded_options = json.loads(json.dumps(options, sort_keys=True, default=str))

    def record(p: Path, rec: dict) -> None:         # with its options: a folder may mix runs of other ones
        summary.set(scan_stem(p), dict(rec, stamp=stamp(p), options=recorded_options))

    def stale(p: Path) -> str:
        with summary.current() as s:
            was = s["scans"].get(scan_stem(p))
            if was is None or was.get("stamp") == stamp(p):
                return ""
            summary.set(scan_stem(p), None)
            return stale_note(set_aside(work.outputs(p), out), out)

    try:
        res = run_batch(items, work, lambda p: not overwrite and recorded_done(summary.data["scans"], scan_stem(p),
                                                                                 work.outputs(p)[0], stamp(p)),
                        desc=desc, progress=progress, jobs=jobs, on_done=record, on_failed=stale)
    except BaseException:
        summary.fold()                          # interrupted: the records so far in summary.json too
        raise
    summary.close(res, items, finish)
    return res.exit_code
