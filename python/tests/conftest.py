"""Shared fixtures: the repository's fixture models converted once per session (through the
package's own ``convert``), the ``moto`` binary the results are compared with, and readers for
the fixture files."""

import json
import os
import pathlib
import struct
import subprocess

import numpy as np
import pytest

# Before the native module opens a device:
# a runtime folder for Mesa on a headless machine.
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")

import moto_wgpu  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
CLIP = "calvin_2786_2850"
INSTR = "pick up the red block"
FRAMES = [FIXTURES / "inputs" / f"{CLIP}_f{k:03d}.png" for k in (0, 5, 10, 15, 20)]
VIDEOS = sorted((FIXTURES / "videos").glob("*.mp4"))


def moto_bin() -> pathlib.Path:
    """The CLI the package must agree with: MOTO_BIN, else the release build of this tree."""
    p = pathlib.Path(os.environ.get("MOTO_BIN", ROOT / "target" / "release" / "moto"))
    if not p.exists():
        pytest.fail(f"{p} is missing: build it with `cargo build --release` (or set MOTO_BIN)")
    return p


def cli(*args, ok=True) -> subprocess.CompletedProcess:
    r = subprocess.run([str(moto_bin()), *map(str, args)], capture_output=True, text=True, timeout=600)
    if ok and r.returncode != 0:
        raise AssertionError(f"moto {' '.join(map(str, args))} failed: {r.stderr}")
    return r


def cli_json(*args):
    return json.loads(cli(*args).stdout)


def read_safetensors(path) -> dict:
    """Every tensor of a safetensors file as a numpy array."""
    b = pathlib.Path(path).read_bytes()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8 : 8 + n])
    dtypes = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32, "U8": np.uint8, "BOOL": np.bool_}
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        a, e = v["data_offsets"]
        out[k] = np.frombuffer(b[8 + n + a : 8 + n + e], dtype=dtypes[v["dtype"]]).reshape(v["shape"])
    return out


def png(path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


@pytest.fixture(scope="session")
def models(tmp_path_factory) -> dict:
    """The fixture models converted with moto_wgpu.convert, by name."""
    root = tmp_path_factory.mktemp("models")
    official = FIXTURES / "official"
    out = {}
    for name in ["latent_motion_tokenizer", "moto_gpt_pretrained", "moto_gpt_finetuned_calvin"]:
        t5 = None if name == "latent_motion_tokenizer" else official / "t5"
        report = moto_wgpu.convert(official / name, official / "vit-mae", root / name, t5=t5)
        assert report["tensors"] > 0 and report["parameters"] > 0
        out[name] = root / name
    return out


@pytest.fixture(scope="session")
def device() -> "moto_wgpu.Device":
    return moto_wgpu.Device()
