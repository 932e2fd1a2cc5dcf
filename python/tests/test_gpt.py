"""Moto-GPT: generation and scoring equal the CLI's (and the fixtures' ids)."""

import numpy as np
import pytest

import moto_wgpu
from conftest import FIXTURES, FRAMES, INSTR, cli_json, png, read_safetensors


@pytest.fixture(scope="module")
def gpt(models, device):
    return moto_wgpu.MotoGPT.load(models["moto_gpt_pretrained"], models["latent_motion_tokenizer"], device=device)


@pytest.mark.parametrize("how", [{}, {"beam": 5}, {"sample": True, "seed": 3, "top_k": 20}], ids=["greedy", "beam5", "sample"])
def test_generate_equals_the_cli(gpt, models, tmp_path, how):
    ids, frames = gpt.generate(png(FRAMES[0]), INSTR, frames=4, **how)
    assert ids.shape == (4, 8) and ids.dtype == np.int64
    assert frames.shape == (4, 64, 64, 3) and frames.dtype == np.uint8
    flags = {"beam": ["--beam", "5"], "sample": ["--sample", "--seed", "3", "--top-k", "20"]}
    extra = [a for k in how if k in flags for a in flags[k]]
    want = cli_json("generate", "--gpt", models["moto_gpt_pretrained"], "--tokenizer", models["latent_motion_tokenizer"], "--frame", FRAMES[0], "--instruction", INSTR, "--frames", 4, "--out", tmp_path / "g.gif", "--json", "--quiet", *extra)
    np.testing.assert_array_equal(ids, np.array(want["ids"]).reshape(ids.shape))
    if not how or "beam" in how:
        ex = read_safetensors(FIXTURES / "expected" / "generation.safetensors")
        name = "beam5" if how else "greedy"
        np.testing.assert_array_equal(ids, ex[f"{name}.latent_motion_ids"])


def test_score_equals_the_cli(gpt, models):
    s = gpt.score([png(f) for f in FRAMES], INSTR)
    want = cli_json("score", "--gpt", models["moto_gpt_pretrained"], "--tokenizer", models["latent_motion_tokenizer"], "--instruction", INSTR, "--json", *FRAMES)
    np.testing.assert_array_equal(s["ids"], np.array(want["ids"]))
    np.testing.assert_array_equal(s["per_token"], np.array(want["per_token"], dtype=np.float32))
    np.testing.assert_array_equal(s["per_step"], np.array(want["per_step"], dtype=np.float32))
    assert s["total"] == want["total"]
    assert s["per_token"].shape == (4, 8) and s["per_step"].shape == (4,)


def test_bad_input(gpt, models):
    with pytest.raises(ValueError, match="1..=256"):
        gpt.generate(png(FRAMES[0]), INSTR, frames=100000)
    with pytest.raises(ValueError, match="empty"):
        gpt.generate(png(FRAMES[0]), "  ")
    with pytest.raises(ValueError, match="at least two frames"):
        gpt.score([png(FRAMES[0])], INSTR)
    with pytest.raises(ValueError, match="not a Moto-GPT"):
        moto_wgpu.MotoGPT.load(models["latent_motion_tokenizer"], models["latent_motion_tokenizer"])
