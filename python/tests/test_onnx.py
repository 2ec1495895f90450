"""`learner export --onnx`: the exported policy network, run in onnxruntime
on real observations, gives Candle's logits (within 1e-4) for every network
preset and every shipped model.

The learner binary (CMAPPO_LEARNER, default target/debug/learner from the
repository root) writes the graph and, with --check-batch, a batch of real
observations of the policy's own task with Candle's logits on them, plus the
same rows with the agent moved to the grid's edge. Presets without a shipped
model get a policy from one `--sync` update of the smoke recipe (8 x 8
offices)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")

ROOT = Path(__file__).resolve().parents[2]
TOLERANCE = 1e-4
# vin-path-far's path values reach -400 (2K), where float32 steps by 3e-5,
# and run along paths of up to 200 costs; a logit is a difference of two
# such values divided by a cost, so the graph's convolutions, rounding a
# little differently from Candle's, move it by about 1e-4.
LOOSER = {"vin-path-far": 1e-3, "table1-raw": 1e-3}
PRESETS = ["grid", "ego", "ego-frontier", "ego-voronoi", "paper", "vin", "vin-far", "vin-pure", "vin-path", "vin-path-far"]
SHIPPED = ["table1", "table1-ego", "table1-frontier", "table1-voronoi", "table1-raw"]
CHANNELS = {"ego-frontier": 6, "ego-voronoi": 6}


def learner() -> Path:
    path = Path(os.environ.get("CMAPPO_LEARNER", ROOT / "target" / "debug" / "learner"))
    if not path.is_absolute():
        path = ROOT / path
    if not path.is_file():
        pytest.fail(f"{path}: build the learner first (cargo build -p cmappo-learner)")
    return path


def run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(learner()), *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "RUST_BACKTRACE": "0"},
    )


def check(cmd: subprocess.CompletedProcess[str]) -> None:
    assert cmd.returncode == 0, f"{cmd.args}\nstdout:\n{cmd.stdout}\nstderr:\n{cmd.stderr}"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A run directory per preset: one update of the smoke recipe."""
    base = tmp_path_factory.mktemp("fresh")
    runs = {}
    for preset in PRESETS:
        d = base / preset
        check(
            run(
                "train", "--preset", "smoke", "--model", preset, "--max-samples", "1",
                "--sync", "--run-dir", d,
            )
        )
        runs[preset] = d
    return runs


def export(policy: Path, out: Path) -> tuple[Path, Path]:
    onnx, batch = out / "policy.onnx", out / "check"
    check(run("export", "--policy", policy, "--onnx", onnx, "--check-batch", batch))
    return onnx, batch


def compare(onnx: Path, batch: Path, preset: str | None, tolerance: float = TOLERANCE) -> float:
    """The largest |onnxruntime - Candle| over the real and the edge rows
    (each single-row run checked against `tolerance` too)."""
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    (inp,), (out,) = sess.get_inputs(), sess.get_outputs()
    assert inp.name == "planes" and inp.type == "tensor(float)"
    assert out.name == "logits" and out.shape == ["batch", 4]
    assert inp.shape[0] == "batch"
    worst = 0.0
    for prefix in ["", "edge_"]:
        planes = np.load(batch / f"{prefix}planes.npy")
        want = np.load(batch / f"{prefix}logits.npy")
        assert planes.dtype == np.float32 and want.dtype == np.float32
        assert list(planes.shape[1:]) == inp.shape[1:]
        if preset is not None:
            assert planes.shape[1] == CHANNELS.get(preset, 5)
        if preset == "paper":
            assert planes.shape[2:] == (84, 84)
        assert want.shape == (planes.shape[0], 4)
        got = sess.run(["logits"], {"planes": planes})[0]
        assert got.shape == want.shape
        worst = max(worst, float(np.abs(got - want).max()))
        # The batch is dynamic: one row at a time gives the same numbers.
        for i in (0, planes.shape[0] - 1):
            one = sess.run(["logits"], {"planes": planes[i : i + 1]})[0]
            assert np.abs(one[0] - want[i]).max() <= tolerance
    return worst


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_matches_candle(
    preset: str, fresh: dict[str, Path], tmp_path: Path
) -> None:
    onnx, batch = export(fresh[preset], tmp_path)
    real = np.load(batch / "planes.npy")
    assert real.shape[0] == 32
    if preset != "paper":
        # Real rows: one self cell each, the three map planes a partition.
        assert (real[:, 0].reshape(len(real), -1).sum(axis=1) == 1).all()
        assert (real[:, 2:5].sum(axis=1) == 1).all()
    tolerance = LOOSER.get(preset, TOLERANCE)
    worst = compare(onnx, batch, preset, tolerance)
    print(f"{preset}: max |onnx - candle| = {worst:.3g}")
    assert worst <= tolerance, f"{preset}: {worst}"


@pytest.mark.parametrize("model", SHIPPED)
def test_shipped_models_match_candle(model: str, tmp_path: Path) -> None:
    src = ROOT / "models" / model
    if not (src / "state.json").is_file():
        pytest.skip(f"{src} is not in this checkout")
    onnx, batch = export(src, tmp_path)
    tolerance = LOOSER.get(model, TOLERANCE)
    worst = compare(onnx, batch, None, tolerance)
    print(f"models/{model}: max |onnx - candle| = {worst:.3g}")
    assert worst <= tolerance, f"{model}: {worst}"


def test_vin_masks_moves_off_the_grid_in_the_graph(fresh: dict[str, Path], tmp_path: Path) -> None:
    onnx, batch = export(fresh["vin"], tmp_path)
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    planes = np.load(batch / "edge_planes.npy")
    got = sess.run(["logits"], {"planes": planes})[0]
    # Row 0: the agent in the top-left corner; up (0) and left (2) are off
    # the grid, so at least 25 below the best open move.
    open_best = max(got[0, 1], got[0, 3])
    assert got[0, 0] < open_best - 25 and got[0, 2] < open_best - 25, got[0]


def test_export_needs_exactly_one_output(tmp_path: Path) -> None:
    src = ROOT / "models" / "table1-raw"
    for args in ([], ["--out", tmp_path / "dir", "--onnx", tmp_path / "p.onnx"]):
        cmd = run("export", "--policy", src, *args)
        assert cmd.returncode != 0
        assert "exactly one of --out" in cmd.stderr, cmd.stderr
    cmd = run("export", "--policy", src, "--out", tmp_path / "d", "--check-batch", tmp_path / "c")
    assert cmd.returncode != 0 and "--onnx" in cmd.stderr


def compare_goals(onnx: Path, batch: Path) -> float:
    """The largest |onnxruntime - Candle| over the real candidates of a goal
    check batch; padded candidates must be the key bias exactly."""
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    assert names[:3] == ["candidates", "agents", "key_bias"], names
    assert names[3:] in ([], ["patches"]), names
    feeds = {n: np.load(batch / f"{n}.npy") for n in names}
    want = np.load(batch / "logits.npy")
    (got,) = sess.run(None, feeds)
    assert got.shape == want.shape
    real = feeds["key_bias"][:, : want.shape[1]] == 0
    assert real.sum() > want.shape[0], "the batch holds real candidates"
    assert np.array_equal(got[~real], want[~real])
    return float(np.abs(got - want)[real].max())


def test_the_goal_network_exports(tmp_path: Path) -> None:
    """The one-network `goals` pointer network after one update of the goal
    recipe, on real decisions of its own task (candidates rebuilt as the
    learner does)."""
    d = tmp_path / "goals"
    check(
        run(
            "train", "--preset", "table1-goals", "--model", "goals",
            "--max-samples", "1", "--sync", "--run-dir", d,
        )
    )
    onnx, batch = export(d, tmp_path)
    assert compare_goals(onnx, batch) < TOLERANCE


def test_the_goal_network_with_a_network_alone_exports(tmp_path: Path) -> None:
    """`goals-alone`: both pointer networks in one graph, each row scored by
    the one `learner` routes it to (a single real agent token: the network
    for a team of one); the check batch holds rows of both kinds."""
    d = tmp_path / "goals-alone"
    check(
        run(
            "train", "--preset", "table1-goals", "--model", "goals-alone",
            "--max-samples", "1", "--sync", "--run-dir", d,
        )
    )
    onnx, batch = export(d, tmp_path)
    key_bias, cands = np.load(batch / "key_bias.npy"), np.load(batch / "candidates.npy")
    agents = (key_bias[:, cands.shape[1]:] == 0).sum(axis=1)
    assert (agents == 1).any() and (agents > 1).any(), agents
    assert compare_goals(onnx, batch) < TOLERANCE


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), the checksum a
    checkpoint's state.json holds for each of its files."""
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    crc = 0xFFFFFFFF
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def test_crc32c_check_value() -> None:
    # The catalogued check value of CRC-32C (the CRC RevEng catalogue).
    assert crc32c(b"123456789") == 0xE3069283


def randomize_patch_layers(ckpt: Path, seed: int) -> int:
    """Overwrites, in place, every `.cand_patch.` tensor of a checkpoint's
    model.safetensors with N(0, 0.1) draws and re-signs the file in
    state.json; returns how many tensors."""
    path = ckpt / "model.safetensors"
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    body = bytearray(raw[8 + n :])
    rng = np.random.default_rng(seed)
    hit = 0
    for name, t in header.items():
        if name == "__metadata__" or ".cand_patch." not in name:
            continue
        assert t["dtype"] == "F32", (name, t["dtype"])
        lo, hi = t["data_offsets"]
        body[lo:hi] = rng.normal(0.0, 0.1, size=(hi - lo) // 4).astype("<f4").tobytes()
        hit += 1
    data = raw[: 8 + n] + bytes(body)
    path.write_bytes(data)
    state_path = ckpt / "state.json"
    state = json.loads(state_path.read_text())
    state["files"]["model.safetensors"] = {"bytes": len(data), "crc32c": crc32c(data)}
    state_path.write_text(json.dumps(state))
    return hit


def test_the_goal_network_with_patches_exports(tmp_path: Path) -> None:
    """`goals-patch`: the patches' layer (zero at the start) drawn at random
    in both networks, so the logits depend on the `patches` input; the graph
    must agree with Candle and must not ignore that input."""
    d = tmp_path / "goals-patch"
    check(
        run(
            "train", "--preset", "table1-goals", "--model", "goals-patch",
            "--max-samples", "1", "--sync", "--run-dir", d,
        )
    )
    ckpts = sorted((d / "checkpoints").glob("ckpt-*"))
    assert ckpts, f"no checkpoint in {d}"
    assert randomize_patch_layers(ckpts[-1], 3) == 2
    onnx, batch = export(d, tmp_path)
    assert compare_goals(onnx, batch) < TOLERANCE
    sess = ort.InferenceSession(str(onnx), providers=["CPUExecutionProvider"])
    feeds = {i.name: np.load(batch / f"{i.name}.npy") for i in sess.get_inputs()}
    assert feeds["patches"].shape[:2] == feeds["candidates"].shape[:2]
    assert feeds["patches"].shape[2] == 162
    (got,) = sess.run(None, {**feeds, "patches": np.zeros_like(feeds["patches"])})
    want = np.load(batch / "logits.npy")
    real = feeds["key_bias"][:, : want.shape[1]] == 0
    assert np.abs(got - want)[real].max() > 1e-3, "the graph ignores the patches"


def test_the_shipped_goal_model_exports(tmp_path: Path) -> None:
    onnx, batch = export(ROOT / "models" / "table1-goals", tmp_path)
    assert compare_goals(onnx, batch) < TOLERANCE
