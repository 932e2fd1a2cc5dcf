"""convert, inspect, adapters and devices from Python."""

import shutil

import pytest

import moto_wgpu
from conftest import FIXTURES


def test_inspect_verifies_and_a_changed_file_is_refused(models, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(models["latent_motion_tokenizer"], d)
    report = moto_wgpu.inspect(d, verify=True)
    assert "latent_motion_tokenizer" in report and "verify model.safetensors: ok" in report
    w = d / "model.safetensors"
    b = bytearray(w.read_bytes())
    b[len(b) // 2] ^= 1
    w.write_bytes(bytes(b))
    with pytest.raises(ValueError, match="model.safetensors"):
        moto_wgpu.inspect(d, verify=True)
    with pytest.raises(ValueError, match="checksum"):
        moto_wgpu.Tokenizer.load(d)


def test_convert_refuses_to_overwrite_its_inputs_and_bad_dtypes(tmp_path):
    ck = tmp_path / "ck"
    shutil.copytree(FIXTURES / "official" / "latent_motion_tokenizer", ck)
    with pytest.raises(ValueError, match="overlaps"):
        moto_wgpu.convert(ck, FIXTURES / "official" / "vit-mae", ck, force=True)
    assert (ck / "pytorch_model.bin").exists()
    with pytest.raises(ValueError, match="dtype"):
        moto_wgpu.convert(ck, FIXTURES / "official" / "vit-mae", tmp_path / "out", dtype="bf16")
    r = moto_wgpu.convert(ck, FIXTURES / "official" / "vit-mae", tmp_path / "out16", dtype="f16")
    assert r["kind"] == "latent_motion_tokenizer"
    with pytest.raises(FileNotFoundError):
        moto_wgpu.convert(tmp_path / "nowhere", FIXTURES / "official" / "vit-mae", tmp_path / "x")


def test_adapters_and_a_shared_device(models, device):
    names = moto_wgpu.adapters()
    assert names and all(isinstance(n, str) for n in names)
    assert device.name
    tok = moto_wgpu.Tokenizer.load(models["latent_motion_tokenizer"], device=device)
    pol = moto_wgpu.Policy.load(models["moto_gpt_finetuned_calvin"], device=device)
    assert tok.config["codebook_size"] == 128 and pol.action_dim == 7
