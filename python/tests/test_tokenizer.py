"""Tokenizer: ids equal the fixtures' and the CLI's for every input form, decode and imitate
equal the CLI's pictures, bad input raises the right exception."""

import numpy as np
import pytest

import moto_wgpu
from conftest import CLIP, FIXTURES, FRAMES, VIDEOS, cli, cli_json, png, read_safetensors


@pytest.fixture(scope="module")
def tok(models, device):
    return moto_wgpu.Tokenizer.load(models["latent_motion_tokenizer"], device=device)


def cli_ids(model, *inputs, stride=1):
    pairs = cli_json("tokenize", "--model", model, "--json", "--quiet", "--stride", stride, *inputs)["pairs"]
    return np.array([p["ids"] for p in pairs], dtype=np.int64)


def test_ids_equal_the_fixture_and_the_cli_for_every_input_form(tok, models):
    want = read_safetensors(FIXTURES / "expected" / "tokenizer.safetensors")[f"{CLIP}.pairs.indices"].astype(np.int64)
    arrays = [png(f) for f in FRAMES]
    forms = {
        "list of arrays": arrays,
        "array (T, H, W, 3)": np.stack(arrays),
        "folder": FIXTURES / "inputs",
        "list of paths": [str(f) for f in FRAMES],
    }
    for name, frames in forms.items():
        ids = tok.tokenize(frames)
        assert ids.dtype == np.int64 and ids.shape == (4, tok.config["m_former"]["query_num"]), name
        np.testing.assert_array_equal(ids, want.reshape(ids.shape), err_msg=name)
    np.testing.assert_array_equal(tok.tokenize(arrays), cli_ids(models["latent_motion_tokenizer"], *FRAMES))
    np.testing.assert_array_equal(tok.tokenize(np.stack(arrays), stride=2), cli_ids(models["latent_motion_tokenizer"], *FRAMES, stride=2))
    # A non-contiguous view reads as its values.
    np.testing.assert_array_equal(tok.tokenize(np.stack(arrays)[:, ::-1, :, :][:, ::-1]), want.reshape(4, -1))


@pytest.mark.parametrize("video", VIDEOS, ids=lambda p: p.name)
def test_a_video_tokenizes_as_the_cli_reads_it(tok, models, video):
    ids = tok.tokenize(video, stride=5)
    np.testing.assert_array_equal(ids, cli_ids(models["latent_motion_tokenizer"], video, stride=5))
    assert len(ids) >= 3


def test_decode_and_imitate_equal_the_cli(tok, models, tmp_path):
    model = models["latent_motion_tokenizer"]
    ids = tok.tokenize([png(FRAMES[0]), png(FRAMES[1])])[0]
    out = tmp_path / "next.png"
    cli("decode", "--model", model, "--frame", FRAMES[0], "--ids", ",".join(map(str, ids)), "--out", out)
    got = tok.decode(png(FRAMES[0]), ids.tolist())
    assert got.dtype == np.uint8 and got.shape == png(out).shape
    np.testing.assert_array_equal(got, png(out))
    np.testing.assert_array_equal(tok.decode(str(FRAMES[0]), ids), got)
    frames_dir = tmp_path / "imitation"
    cli("imitate", "--model", model, "--demo", *FRAMES, "--frame", FRAMES[2], "--out", tmp_path / "x.gif", "--frames-dir", frames_dir, "--quiet")
    want = np.stack([png(p) for p in sorted(frames_dir.glob("*.png"))])
    np.testing.assert_array_equal(tok.imitate([png(f) for f in FRAMES], png(FRAMES[2])), want)


def test_bad_input_raises_the_exception_a_caller_expects(tok, models, tmp_path):
    f = png(FRAMES[0])
    with pytest.raises(FileNotFoundError):
        moto_wgpu.Tokenizer.load(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="not a latent motion tokenizer"):
        moto_wgpu.Tokenizer.load(models["moto_gpt_pretrained"])
    with pytest.raises(ValueError, match="uint8"):
        tok.tokenize(np.zeros((3, 8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        tok.tokenize(np.zeros((3, 8, 8), np.uint8))
    with pytest.raises(ValueError, match="at least two frames"):
        tok.tokenize([f])
    with pytest.raises(ValueError, match="share a size"):
        tok.tokenize([f, f[:10]])
    with pytest.raises(ValueError, match="stride"):
        tok.tokenize([f, f], stride=0)
    with pytest.raises(ValueError, match="codebook range"):
        tok.decode(f, [0, 1, 2, 3, 4, 5, 6, 128])
    with pytest.raises(ValueError, match="needs 8 ids"):
        tok.decode(f, [0, 1])
    with pytest.raises(FileNotFoundError):
        tok.tokenize(tmp_path / "no-such.mp4")
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(VIDEOS[0].read_bytes()[: VIDEOS[0].stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.mp4"):
        tok.tokenize(cut)
    with pytest.raises(RuntimeError):
        moto_wgpu.Device("no-such-adapter")
