"""The two halves of `scripts/wheels --check`, each run by the CPython of one architecture.

    wheel_check.py cost MODEL PHOTO OUT.npy     the installed module's cost image of PHOTO
    wheel_check.py compare X86.npy OTHER.npy... each against the x86_64 one: max |difference|
                                                <= 1e-3, else exit 1

The engine: MODEL's autoencoder on seeded ViT-S/14 weights at 112 px, 30 superpixels (what
`stepp infer --seeded-weights --size 112 --segments 30` runs).
"""

import platform
import sys

TOLERANCE = 1e-3


def cost(model, photo, out):
    import numpy as np

    import stepp

    engine = stepp.Engine(model, weights="seeded", size=112, segments=30)
    result = engine.process(stepp.read_image(photo))
    np.save(out, result.cost)
    print(
        f"{platform.machine()}: stepp {stepp.__version__}: cost {result.cost.shape}, "
        f"mean {float(result.cost.mean()):.6f}, engine {result.engine_ms:.0f} ms"
    )


def compare(reference, *others):
    import numpy as np

    want = np.load(reference)
    worst = 0.0
    for path in others:
        got = np.load(path)
        if got.shape != want.shape:
            sys.exit(f"{path}: cost image {got.shape}, the x86_64 one {want.shape}")
        diff = float(np.abs(got.astype(np.float64) - want).max())
        if not np.isfinite(got).all():
            diff = float("inf")
        print(f"{path}: max |difference| from the x86_64 cost image {diff:.3g}")
        worst = max(worst, diff)
    if worst > TOLERANCE:
        sys.exit(f"the aarch64 cost image differs by {worst:.3g} > {TOLERANCE}")


if __name__ == "__main__":
    what, args = sys.argv[1], sys.argv[2:]
    {"cost": cost, "compare": compare}[what](*args)
