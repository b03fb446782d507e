"""STEPP traversability estimation from Python, on stepp's wgpu engine.

    import numpy as np
    import stepp

    eng = stepp.Engine(model="weights/all_ViT_small_input_700_big_nn_checkpoint_20240827-1935.pth")
    r = eng.process(rgb)            # rgb: (H, W, 3) uint8
    r.cost                          # float32 (H, W); traversable below eng.threshold
    r.segments, r.segment_costs     # int32 (S, S) superpixels, float32 (n,) their costs

The engine opens a model exactly as the `stepp` command line does (the checkpoint's
recorded input size and superpixel settings, the fastest backend here), so the numbers
equal `stepp infer`'s. `process` releases the GIL: threads run engines concurrently.

The offline half: `stepp.extract(bag, out, ...)` (what `stepp extract` does, returning a
`stepp.Dataset`), `stepp.train(datasets, out, ...)` (what `stepp train` does); over many
bags on Ray, `stepp.ray.extract_bags` (`pip install 'stepp[ray]'`).
"""

from ._stepp import Engine, Result, __version__, read_image
from .offline import Dataset, extract, train

__all__ = ["Engine", "Result", "read_image", "__version__", "Dataset", "extract", "train"]
