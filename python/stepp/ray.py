"""Extraction of many bags on Ray (`pip install 'stepp[ray]'`): bags are the tasks, each
Ray actor holds one `stepp.Engine` (the backbone loads once per worker, not once per bag),
and each bag's dataset goes to its own folder, which `stepp.train([...])` or
`stepp train --dataset ...` merge.

    import ray, stepp.ray
    ray.init()                      # or ray.init(address="auto") on a cluster
    done = stepp.ray.extract_bags(["a.mcap", "b.mcap"], "datasets", num_gpus=1,
                                  weights="dinov2_vits14_reg4.pth", size=700)
    stepp.train([r["dataset"] for r in done.values() if r["ok"]], "model.safetensors")

A bag's dataset is extracted into OUT/<stem>.partial (appended frame by frame, as
`stepp extract` appends) and renamed to OUT/<stem> once complete, with the bag and the
settings recorded in OUT/<stem>/extraction.json: a worker killed mid-bag leaves only the
.partial folder, which a rerun resumes; a folder OUT/<stem> is finished, and a rerun with
the same settings skips it. OUT and the bags must be at the same paths on every node
(shared storage) when the workers run on several machines.
"""

import inspect
import json
import logging
import os
import time
import uuid
from typing import Callable, Dict, Iterable, Optional

try:
    import ray
except ImportError as e:  # pragma: no cover - the extra is not installed
    raise ImportError("stepp.ray needs Ray: pip install 'stepp[ray]'") from e

from ._stepp import Engine

log = logging.getLogger("stepp.ray")

RECORD = "extraction.json"
_FORMAT = "stepp-ray-bag-v1"


def _keyword_defaults(fn, skip=("self", "bag", "out", "progress")) -> Dict[str, object]:
    """The settings a Rust method takes, with their defaults, from its signature: one
    list of names and defaults, the binding's own."""
    return {p.name: p.default for p in inspect.signature(fn).parameters.values()
            if p.name not in skip and p.default is not inspect.Parameter.empty}


_EXTRACT_DEFAULTS = _keyword_defaults(Engine.extract)
_ENGINE_KEYS = ("model", "weights", "size", "backend", "precision", "segments", "compactness",
                "adapter")


def _split_settings(settings: dict):
    engine = {k: settings.pop(k) for k in _ENGINE_KEYS if k in settings}
    unknown = sorted(set(settings) - set(_EXTRACT_DEFAULTS))
    if unknown:
        raise TypeError(f"extract_bags: unknown settings {unknown}; known: "
                        f"{sorted(_ENGINE_KEYS + tuple(_EXTRACT_DEFAULTS))}")
    extract = dict(_EXTRACT_DEFAULTS)
    extract.update(settings)
    from .offline import _numbers

    extract["extrinsic"] = _numbers(extract.get("extrinsic"), "extrinsic")
    extract["intrinsics"] = _numbers(extract.get("intrinsics"), "intrinsics")
    for k in ("model", "weights"):
        if engine.get(k) is not None and engine[k] != "seeded":
            p = os.fspath(engine[k])
            # a path the workers find wherever they run (a fetch name stays a name)
            engine[k] = os.path.abspath(p) if os.path.exists(p) else p
    # JSON-shaped, as the record on disk holds them
    return json.loads(json.dumps(engine)), json.loads(json.dumps(extract))


def _named(bag: str, e: BaseException) -> str:
    msg = f"{type(e).__name__}: {e}" if not isinstance(e, (OSError, ValueError)) else str(e)
    return msg if bag in msg else f"{bag}: {msg}"


def _write_json(path: str, value: dict):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(value, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _sync_dir(path: str):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Worker:
    """One Ray actor: one engine, bags one after another. A threaded actor (two calls at
    once), so that `progress` answers while `extract` runs (the engine releases the GIL)."""

    def __init__(self, engine_settings: dict):
        self._error = None
        self._state = None
        try:
            self.engine = Engine(**engine_settings)
        except Exception as e:  # told by ready(): a bad setting is no bag's fault
            self._error = (type(e).__name__, str(e))

    def ready(self):
        return self._error

    def progress(self):
        return self._state

    def extract(self, bag: str, dest: str, settings: dict) -> dict:
        try:
            return self._extract(bag, dest, settings)
        except Exception as e:  # one bad bag never stops the others
            return {"ok": False, "error": _named(bag, e)}
        finally:
            self._state = None

    def _extract(self, bag, dest, settings):
        record = {"format": _FORMAT, "bag": bag, "settings": settings,
                  "extractor": json.loads(self.engine._extractor_json)}
        if os.path.exists(dest):
            try:
                with open(os.path.join(dest, RECORD)) as f:
                    old = json.load(f)
            except (OSError, ValueError) as e:
                raise ValueError(f"{dest} is there but not a finished extract_bags folder "
                                 f"({e}); move it away or use another out_dir") from None
            rows = old.pop("rows", None)
            if old != record:
                differ = sorted(k for k in record if old.get(k) != record[k])
                raise ValueError(f"{dest} holds an extraction with other {', '.join(differ)} "
                                 f"({ {k: old.get(k) for k in differ} }); move it away or use "
                                 f"another out_dir")
            return {"ok": True, "dataset": dest, "rows": rows, "skipped": True}
        partial = dest + ".partial"
        self._state = {"bag": bag, "frames_done": 0, "frames_total": None, "rows": None}

        def on_progress(event):
            if "frames_done" in event:
                self._state = dict(event)

        summary = self.engine.extract(bag, partial, progress=on_progress, **settings)
        record["rows"] = summary["rows"]
        _write_json(os.path.join(partial, RECORD), record)
        os.rename(partial, dest)  # the commit: only a finished folder has the bag's name
        _sync_dir(os.path.dirname(dest))
        return {"ok": True, "dataset": dest, "rows": summary["rows"], "skipped": False}


def _stem(bag: str) -> str:
    name = os.path.basename(os.path.normpath(bag))
    stem, ext = os.path.splitext(name)
    return stem if ext else name


def _size(bag: str) -> int:
    try:
        if os.path.isdir(bag):
            return sum(e.stat().st_size for e in os.scandir(bag) if e.is_file())
        return os.path.getsize(bag)
    except OSError:
        return 0


def _workers_fitting(num_cpus: float, num_gpus: float) -> int:
    res = ray.cluster_resources()
    n = []
    if num_cpus > 0:
        n.append(int(res.get("CPU", 0) // num_cpus))
    if num_gpus > 0:
        if res.get("GPU", 0) < num_gpus:
            raise ValueError(f"num_gpus={num_gpus} per worker, but the Ray cluster has "
                             f"{res.get('GPU', 0):g} GPUs")
        n.append(int(res["GPU"] // num_gpus))
    return max(1, min(n) if n else 1)


def extract_bags(bags: Iterable, out_dir, *, num_gpus: float = 0, num_cpus: float = 1,
                 workers: Optional[int] = None,
                 progress: Optional[Callable[[dict], None]] = None,
                 poll_s: float = 1.0, **extract_settings) -> Dict[str, dict]:
    """Extract each bag into out_dir/<bag stem> on Ray actors, each holding one
    stepp.Engine and asking for num_gpus GPUs and num_cpus CPUs (so Ray places one actor
    per GPU with num_gpus=1). workers: how many actors (None: as many as the cluster's
    CPUs and GPUs hold, at most one per bag). extract_settings: stepp.extract's (model,
    weights, size, backend, precision, segments, compactness, adapter, and the frame
    settings every, skip, limit, horizon_frames, ...).

    Returns {bag: {"ok": True, "dataset": path, "rows": n, "skipped": bool}} (skipped: the
    folder was finished by an earlier run with the same settings), or for a bag that
    failed {"ok": False, "error": "..."} naming the bag and the cause (a corrupt bag, a
    worker that died): one bad bag never stops the others, and a rerun resumes what a
    failed bag committed. Progress per bag goes to the logger "stepp.ray" and to
    progress(event), event a dict with "bag" and "event": "started" (with "worker", the
    actor's name), "frames" (frames_done, frames_total, rows; polled every poll_s) or
    "finished" (the bag's result). A bad engine setting (no weights, no GPU) raises."""
    bags = [os.fspath(b) for b in bags]
    if len(set(bags)) != len(bags):
        raise ValueError("extract_bags: a bag is listed twice")
    stems: Dict[str, str] = {}
    for b in bags:
        s = _stem(b)
        if s in stems:
            raise ValueError(f"extract_bags: {stems[s]} and {b} would share the folder {s}")
        stems[s] = b
    engine_settings, settings = _split_settings(dict(extract_settings))
    out_dir = os.path.abspath(os.fspath(out_dir))
    os.makedirs(out_dir, exist_ok=True)
    if not ray.is_initialized():
        ray.init()
    n = min(len(bags), workers or _workers_fitting(num_cpus, num_gpus))
    remote = ray.remote(_Worker)
    token = uuid.uuid4().hex[:8]
    results: Dict[str, dict] = {}
    # the largest bags first: the last to finish are the short ones
    pending = sorted(bags, key=_size, reverse=True)
    actors = {}  # name -> handle
    starting = {}  # ready ref -> name
    busy = {}  # extract ref -> (name, bag)
    shown = {}  # bag -> (frames_done, time shown)
    started = [0]

    def tell(event):
        if progress is not None:
            progress(event)

    def start_actor():
        name = f"stepp-extract-{token}-{started[0]}"
        started[0] += 1
        actors[name] = remote.options(name=name, num_cpus=num_cpus, num_gpus=num_gpus,
                                      max_concurrency=2).remote(engine_settings)
        starting[actors[name].ready.remote()] = name

    def give(name):
        if not pending:
            ray.kill(actors.pop(name))
            return
        bag = pending.pop(0)
        dest = os.path.join(out_dir, _stem(bag))
        busy[actors[name].extract.remote(bag, dest, settings)] = (name, bag)
        log.info("%s: started on %s", bag, name)
        tell({"bag": bag, "event": "started", "worker": name})

    def finish(bag, r):
        results[bag] = r
        if r["ok"]:
            log.info("%s: %s rows in %s%s (%d of %d bags)", bag, r["rows"], r["dataset"],
                     ", finished before: skipped" if r["skipped"] else "", len(results),
                     len(bags))
        else:
            log.warning("%s (%d of %d bags)", r["error"], len(results), len(bags))
        tell({"bag": bag, "event": "finished", **r})

    def poll():
        for ref, (name, bag) in list(busy.items()):
            try:
                st = ray.get(actors[name].progress.remote(), timeout=max(poll_s, 1.0))
            except Exception:  # a dying worker: its extract call says so
                continue
            if not st or st.get("frames_total") is None:
                continue
            done, now = st["frames_done"], time.monotonic()
            last = shown.get(bag)
            if last is None or (done != last[0] and now - last[1] >= 5.0):
                shown[bag] = (done, now)
                log.info("%s: %d/%d frames, %d rows", bag, done, st["frames_total"],
                         st["rows"])
            tell({"bag": bag, "event": "frames", "worker": name, **st})

    try:
        for _ in range(n):
            start_actor()
        while pending or busy:
            if not starting and not busy:
                if started[0] >= n + len(bags):
                    for bag in pending:
                        finish(bag, {"ok": False, "error": f"{bag}: no Ray worker could start "
                                     f"({started[0]} tried)"})
                    break
                start_actor()
            ready, _ = ray.wait(list(starting) + list(busy), num_returns=1, timeout=poll_s)
            if not ready:
                poll()
                continue
            ref = ready[0]
            if ref in starting:
                name = starting.pop(ref)
                try:
                    err = ray.get(ref)
                except ray.exceptions.RayActorError:
                    actors.pop(name, None)  # gone before it started: another takes its place
                    if pending:
                        start_actor()
                    continue
                if err:
                    kind = {"FileNotFoundError": FileNotFoundError, "ValueError": ValueError,
                            "OSError": OSError}.get(err[0], RuntimeError)
                    raise kind(f"stepp.Engine on a Ray worker: {err[1]}")
                give(name)
                continue
            name, bag = busy.pop(ref)
            try:
                r = ray.get(ref)
            except ray.exceptions.RayActorError as e:
                cause = str(e).strip().splitlines()
                r = {"ok": False, "error": (
                    f"{bag}: the Ray worker extracting it died "
                    f"({cause[-1] if cause else type(e).__name__}); what it committed stays "
                    f"in {os.path.join(out_dir, _stem(bag))}.partial, and a rerun resumes it")}
                actors.pop(name, None)
                finish(bag, r)
                if pending:
                    start_actor()
                continue
            finish(bag, r)
            give(name)
    finally:
        for a in actors.values():
            ray.kill(a)
    return {b: results[b] for b in bags if b in results}
