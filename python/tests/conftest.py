"""What the Python tests share: the repository, the `stepp` binary (for comparisons with the
command line), the authors' checkpoint in ../shared, and the skips `scripts/test` counts."""

import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared" / "weights" / "stepp-upstream"
CHECKPOINT = SHARED / "all_ViT_small_input_700_big_nn_checkpoint_20240827-1935.pth"
PHOTO = ROOT / "tests" / "fixtures" / "preprocess" / "src.png"
# small and fast: the engine at 112 px, 30 superpixels, seeded ViT-S/14 weights
SETTINGS = dict(weights="seeded", size=112, segments=30, precision="f32")


def stepp_binary():
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "debug" / "stepp"


@pytest.fixture(scope="session")
def checkpoint():
    """The authors' checkpoint; where ../shared is absent the test skips, unless
    scripts/test found it (STEPP_REQUIRE_SHARED=1), where it fails."""
    if not CHECKPOINT.exists():
        if os.environ.get("STEPP_REQUIRE_SHARED") == "1":
            pytest.fail(f"STEPP_REQUIRE_SHARED=1 but {CHECKPOINT} is absent")
        pytest.skip(f"{SHARED} is absent")
    return CHECKPOINT


@pytest.fixture(scope="session")
def engine(checkpoint):
    import stepp

    return stepp.Engine(checkpoint, **SETTINGS)


# The offline half's tests: the 2-block, 64-wide ViT fixture at 56 px, 12 superpixels, on
# walks `stepp synth` renders at 64x48 (a few frames each).
TINY_WEIGHTS = ROOT / "tests" / "fixtures" / "backbone" / "tiny_reg" / "model.pth"
EXTRACT = dict(weights=str(TINY_WEIGHTS), size=56, segments=12, precision="f32",
               horizon_frames=20)


def extract_flags(**settings):
    """The `stepp extract` flags of these settings."""
    flags = []
    for k, v in {**EXTRACT, **settings}.items():
        flags += [f"--{k.replace('_', '-')}", str(v)]
    return flags


def stepp_cli(*args):
    import subprocess

    done = subprocess.run([str(stepp_binary()), *map(str, args)], capture_output=True,
                          text=True)
    assert done.returncode == 0, f"stepp {args}: {done.stderr}"
    return done


@pytest.fixture(scope="session")
def walks(tmp_path_factory):
    """Three bags: walk_a (24 frames), walk_b (48 frames, long enough to be killed in) and
    corrupt.mcap (walk_a cut in half)."""
    d = tmp_path_factory.mktemp("walks")
    out = {}
    for name, frames, seed in (("walk_a", 24, 1), ("walk_b", 48, 2)):
        out[name] = str(d / f"{name}.mcap")
        stepp_cli("synth", "--out", out[name], "--frames", frames, "--size", "64x48",
                  "--seed", seed)
    data = (d / "walk_a.mcap").read_bytes()
    out["corrupt"] = str(d / "corrupt.mcap")
    (d / "corrupt.mcap").write_bytes(data[: len(data) // 2])
    return out
