"""The paper's offline half from Python: `extract` (what `stepp extract` does), `Dataset`
(a dataset folder read back) and `train` (what `stepp train` does). Each calls the Rust
functions the command line calls, with the GIL released; progress goes to a callback, or
to Python's `logging` (loggers "stepp.extract" and "stepp.train")."""

import json
import os
from typing import Callable, List, Optional, Sequence, Union

import numpy as np

from ._stepp import Engine, _open_dataset, _train

PathLike = Union[str, "os.PathLike[str]"]


class Dataset:
    """A dataset folder as `stepp extract` (or `stepp.extract`) wrote it, as committed:
    the rows of frames an extraction still running has not finished are left out, and
    reading writes nothing.

    features: float32 (N, dim), one row per walked superpixel (a copy of features.f32).
    rows: N dicts of bag (as given to the extraction), stamp_ns (the image's stamp),
        segment (the superpixel), segment_pixels and path_pixels (footprint pixels in it).
    dim, extractor (the backbone, size, precision and superpixels it was made with),
    len(ds), path.
    """

    def __init__(self, path: PathLike):
        self.path = os.fspath(path)
        d = _open_dataset(self.path)
        self.dim: int = d["dim"]
        self.extractor: dict = json.loads(d["extractor"])
        self.features: np.ndarray = d["features"]
        self._columns = d
        self._rows: Optional[List[dict]] = None

    @property
    def rows(self) -> List[dict]:
        if self._rows is None:
            d = self._columns
            self._rows = [
                {"bag": b, "stamp_ns": int(t), "segment": int(s), "segment_pixels": int(sp),
                 "path_pixels": int(pp)}
                for b, t, s, sp, pp in zip(d["bag"], d["stamp_ns"], d["segment"],
                                           d["segment_pixels"], d["path_pixels"])
            ]
        return self._rows

    def __len__(self) -> int:
        return self.features.shape[0]

    def __repr__(self) -> str:
        return f"stepp.Dataset({self.path!r}: {len(self)} rows of {self.dim})"


def _numbers(v, what):
    """The CLI's "x y z ..." string form, or a sequence of numbers."""
    if v is None:
        return None
    if isinstance(v, str):
        v = v.replace(",", " ").split()
    try:
        return [float(x) for x in v]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numbers, got {v!r}") from None


def extract(bag: Union[PathLike, Sequence[PathLike]], out: PathLike, model=None, weights=None,
            size=None, backend="auto", *, precision="f16", segments=None, compactness=None,
            adapter=None, progress: Optional[Callable[[dict], None]] = None,
            extrinsic=None, intrinsics=None, **settings) -> Dataset:
    """What `stepp extract --bag BAG... --out OUT` does: the same settings (its flags with
    underscores: every, skip, limit, horizon_frames, horizon_m, footprint, image_topic,
    camera_info_topic, odom_topic, camera_height, extrinsic, intrinsics; size 700, 400
    segments, compactness 15 unless given), the same dataset folder, resumed the same way
    (frames committed by an interrupted run are not extracted again). model: None for the
    backbone alone, as `stepp extract`; a checkpoint to take the size and superpixels it
    recorded. weights: as for Engine ("seeded", a path, None to look them up). progress:
    see Engine.extract. Returns the Dataset."""
    engine = Engine(model, weights=weights, size=size, backend=backend, precision=precision,
                    segments=segments, compactness=compactness, adapter=adapter)
    bags = [os.fspath(b) for b in bag] if isinstance(bag, (list, tuple)) else os.fspath(bag)
    engine.extract(bags, os.fspath(out), progress=progress,
                   extrinsic=_numbers(extrinsic, "extrinsic"),
                   intrinsics=_numbers(intrinsics, "intrinsics"), **settings)
    return Dataset(out)


def train(datasets: Union[PathLike, Dataset, Sequence[Union[PathLike, Dataset]]], out: PathLike,
          *, epochs: int = 200, seed: int = 0, arch=None, val_every: int = 5,
          split: str = "time", val_gap_frames: int = 5, calibration: str = "p95",
          progress: Optional[Callable[[dict], None]] = None) -> dict:
    """What `stepp train --dataset D... --out OUT` does over one or several datasets (the
    per-bag folders of `stepp.ray.extract_bags` train exactly as one folder holding the
    same bags: rows in one order, the time split within each bag): writes the checkpoint,
    OUT.loss.png and OUT.summary.json, and returns the summary. arch: "384-256-...-384" or
    a list of widths (None: the paper's, at the features' width). progress(event) after
    every epoch (epoch, epochs, train_loss, val_loss, eta_s), else the logger "stepp.train"."""
    if isinstance(datasets, (str, os.PathLike, Dataset)):
        datasets = [datasets]
    paths = [d.path if isinstance(d, Dataset) else os.fspath(d) for d in datasets]
    if isinstance(arch, str):
        try:
            arch = [int(w) for w in arch.split("-")]
        except ValueError:
            raise ValueError(f"arch={arch!r}: expected widths like 384-256-384") from None
    summary = _train(paths, os.fspath(out), epochs=epochs, seed=seed, arch=arch,
                     val_every=val_every, split=split, val_gap_frames=val_gap_frames,
                     calibration=calibration, progress=progress)
    return json.loads(summary)
