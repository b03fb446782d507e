from os import PathLike
from typing import Dict, List, Optional, Union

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
        fetch` name such as "stepp-all".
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
        model: Union[str, PathLike],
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
        """The cost of one (H, W, 3) uint8 photo (any strides; a C-contiguous array is read
        in place, so do not write to it while this runs). ValueError for another dtype or
        shape."""
    @property
    def threshold(self) -> float:
        """The cost below which terrain is traversable (0.35 in the paper's mode)."""
    @property
    def size(self) -> int:
        """The engine's square input side."""
    @property
    def info(self) -> Dict[str, str]:
        """What the engine runs: model, architecture, weights, backend, adapter."""
