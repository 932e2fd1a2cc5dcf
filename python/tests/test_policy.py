"""Policy: one call equals `moto act`, `select_action` over an episode equals `moto act
--episode` (and the wrapper's temporal-ensemble fixture), native work releases the GIL."""

import sys
import threading
import time

import numpy as np
import pytest

import moto_wgpu
from conftest import FIXTURES, FRAMES, INSTR, cli_json, png, read_safetensors

EX = FIXTURES / "expected" / "moto_gpt_finetuned_calvin.safetensors"


def policy(models, device, **kw):
    return moto_wgpu.Policy.load(models["moto_gpt_finetuned_calvin"], device=device, **kw)


def test_a_call_equals_moto_act_and_the_fixture(models, device):
    p = policy(models, device, chunk=8, binary_gripper=True)
    got = p.predict_chunk(png(FRAMES[0]), INSTR)
    assert got.dtype == np.float32 and got.shape == (8, 7) == (p.actions_per_call, p.action_dim)
    want = cli_json("act", "--model", models["moto_gpt_finetuned_calvin"], "--frame", FRAMES[0], "--instruction", INSTR, "--chunk", 8, "--binary-gripper", "--json")
    np.testing.assert_array_equal(got, np.array(want["actions"], dtype=np.float32))
    np.testing.assert_allclose(got, read_safetensors(EX)["mlmp1.step_action"], rtol=0, atol=1e-4 * np.abs(got).max())


@pytest.mark.parametrize("ensemble", [False, True], ids=["chunks", "temporal-ensemble"])
def test_select_action_over_an_episode_equals_moto_act_episode(models, device, ensemble):
    opts = {"chunk": 2, "binary_gripper": True, "temporal_ensemble": ensemble}
    p = policy(models, device, **opts)
    got = np.stack([p.select_action({"observation/image": png(f), "prompt": INSTR}) for f in FRAMES])
    flags = ["--chunk", 2, "--binary-gripper"] + (["--temporal-ensemble"] if ensemble else [])
    want = cli_json("act", "--model", models["moto_gpt_finetuned_calvin"], "--episode", *FRAMES, "--instruction", INSTR, "--json", *flags)
    np.testing.assert_array_equal(got, np.array([s["action"] for s in want["steps"]], dtype=np.float32))
    assert want["calls"] == (5 if ensemble else 3)
    # The same episode again after reset; LeRobot's key names too.
    p.reset()
    again = np.stack([p.select_action({"image": png(f), "task": INSTR}) for f in FRAMES])
    np.testing.assert_array_equal(again, got)
    if ensemble:
        p8 = policy(models, device, chunk=8, binary_gripper=True, temporal_ensemble=True)
        fx = read_safetensors(EX)["temporal_ensemble.actions"]
        acts = np.stack([p8.select_action({"image": png(f), "prompt": INSTR}) for f in FRAMES[: len(fx)]])
        np.testing.assert_allclose(acts, fx, rtol=0, atol=1e-4 * np.abs(fx).max())


def test_bad_observations(models, device):
    p = policy(models, device)
    with pytest.raises(ValueError, match="observation/image"):
        p.select_action({"prompt": INSTR})
    with pytest.raises(ValueError, match="prompt"):
        p.select_action({"image": png(FRAMES[0])})
    with pytest.raises(ValueError, match="uint8"):
        p.select_action({"image": png(FRAMES[0]).astype(np.float32), "prompt": INSTR})
    with pytest.raises(ValueError, match="chunk"):
        policy(models, device, chunk=1000)
    with pytest.raises(ValueError, match="fine-tuned"):
        moto_wgpu.Policy.load(models["moto_gpt_pretrained"])


def test_native_work_releases_the_gil(models, device):
    p = policy(models, device)
    frame = png(FRAMES[0])
    p.predict_chunk(frame, INSTR)  # kernels built
    ticks = [0]
    done = threading.Event()

    def count():
        while not done.is_set():
            ticks[0] += 1

    # With a long switch interval the counting thread gets the GIL only when the main thread
    # gives it up: during a call that releases it, not between two bytecodes of its own.
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.05)
    t = threading.Thread(target=count)
    t.start()
    deltas = []
    try:
        time.sleep(0.01)
        for _ in range(5):
            before = ticks[0]
            p.predict_chunk(frame, INSTR)
            deltas.append(ticks[0] - before)
    finally:
        done.set()
        t.join()
        sys.setswitchinterval(interval)
    assert all(d > 0 for d in deltas), deltas
