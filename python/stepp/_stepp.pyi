from os import PathLike
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

def cli(argv: Optional[List[str]] = None) -> int:
    """The `stepp` command line on argv (default sys.argv): the wheel's `stepp` command. Returns
    the exit status."""

def read_image(path: Union[str, PathLike]) -> npt.NDArray[np.uint8]:
    """A PNG or JPEG as an (H, W, 3) uint8 array, decoded as the `stepp` command line does."""

class Result:
    """One frame's results."""

    @property
    def cost(self) -> npt.NDArray[np.float32]:
        """(H, W): the cost at every pixel of the photo (traversable below the threshold)."""
    @property
    def segments(self) -> npt.NDArray[np.int32]:
        """(S, S): the superpixel of every pixel of the engine's square input."""
    @property
    def segment_costs(self) -> npt.NDArray[np.float32]:
        """(n,): each superpixel's cost."""
    @property
    def segment_errors(self) -> npt.NDArray[np.float32]:
        """(n,): each superpixel's reconstruction error, before normalisation."""
    @property
    def engine_ms(self) -> float:
        """Milliseconds the engine itself took (the GIL released)."""

class Engine:
    """A trained STEPP model on this machine's GPU (or CPU adapter), ready for frames.

    model: the authors' .pth or a stepp .safetensors checkpoint, or a `stepp weights
        fetch` name such as "stepp-all"; None: the backbone alone, opened as `stepp
        extract` opens it, for `extract` (`process` needs a model).
    weights: DINOv2 weights (.pth, .safetensors or a folder); None looks them up as the
        CLI does (STEPP_WEIGHTS, STEPP_WEIGHTS_DIR, weights/); "seeded" for seeded random
        ViT-S/14 weights (the features then mean nothing).
    size, segments, compactness: None takes what the checkpoint recorded.
    backend: "auto", "wgpu", "onnx" or "cpu".
    precision: "f16" or "f32".
    normalize: None, "paper", "upstream" or "calibrated".

    Raises FileNotFoundError for a missing file, ValueError for a bad one or a bad setting.
    """

    def __init__(
        self,
        model: Optional[Union[str, PathLike]] = None,
        weights: Optional[Union[str, PathLike]] = None,
        size: Optional[int] = None,
        backend: str = "auto",
        precision: str = "f16",
        segments: Optional[int] = None,
        compactness: Optional[float] = None,
        normalize: Optional[str] = None,
        adapter: Optional[str] = None,
    ) -> None: ...
    def process(self, rgb: npt.NDArray[np.uint8]) -> Result:
        """The cost of one (H, W, 3) uint8 photo (any strides). It is copied in before the
        GIL is released: the result is that of the array as it was at the call, whatever
        other threads write to it meanwhile. ValueError for another dtype or shape."""
    def extract(
        self,
        bag: Union[str, PathLike, Sequence[Union[str, PathLike]]],
        out: Union[str, PathLike],
        *,
        progress: Optional[Callable[[Dict[str, Any]], None]] = None,
        every: int = 1,
        skip: int = 0,
        limit: Optional[int] = None,
        horizon_frames: int = 40,
        horizon_m: Optional[float] = None,
        footprint: float = 0.3,
        image_topic: Optional[str] = None,
        camera_info_topic: Optional[str] = None,
        odom_topic: Optional[str] = None,
        camera_height: Optional[float] = None,
        extrinsic: Optional[Sequence[float]] = None,
        intrinsics: Optional[Sequence[float]] = None,
    ) -> Dict[str, Any]:
        """What `stepp extract --bag BAG... --out OUT` does with this engine's backbone,
        size, superpixels and precision (resumed where an earlier call stopped). progress
        gets a dict per frame (bag, frames_done, frames_total, rows) and per bag (bag,
        finished, new_frames, rows, outside_odometry); without it, the logger
        "stepp.extract". An exception from it, or Ctrl-C, stops the extraction. Returns
        dataset, rows, new_rows and bags."""
    @property
    def _extractor_json(self) -> str: ...
    @property
    def threshold(self) -> float:
        """The cost below which terrain is traversable (0.35 in the paper's mode)."""
    @property
    def size(self) -> int:
        """The engine's square input side."""
    @property
    def info(self) -> Dict[str, str]:
        """What the engine runs: model, architecture, weights, backend, adapter."""

def _open_dataset(path: Union[str, PathLike]) -> Dict[str, Any]: ...
def _train(
    datasets: List[str],
    out: str,
    *,
    epochs: int = 200,
    seed: int = 0,
    arch: Optional[List[int]] = None,
    val_every: int = 5,
    split: str = "time",
    val_gap_frames: int = 5,
    calibration: str = "p95",
    progress: Optional[Callable[[Dict[str, Any]], None]] = None,
) -> str: ...
