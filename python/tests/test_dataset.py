"""Dataset tokenization on Ray Data (a local 2-CPU Ray on 127.0.0.1): ids equal `moto tokenize
--stride`, a killed run resumes without redoing finished videos, a corrupt video lands in
errors.jsonl, LeRobot v2.1 and v3.0 folders (built here from the sample clips) are read by
their metadata."""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

from conftest import VIDEOS, cli_json

ray = pytest.importorskip("ray", reason="the dataset tests need ray[data] (.ci/run installs it)")
pq = pytest.importorskip("pyarrow.parquet")

from moto_wgpu import dataset  # noqa: E402

STRIDE = 5
ENV = {"RAY_USAGE_STATS_ENABLED": "0", "HF_HUB_OFFLINE": "1", "RAY_DISABLE_IMPORT_WARNING": "1"}


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    os.environ.update(ENV)
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    yield
    ray.shutdown()


def cli_ids(model, inp, stride=STRIDE):
    pairs = cli_json("tokenize", "--model", model, "--json", "--quiet", "--stride", stride, inp)["pairs"]
    return [p["ids"] for p in pairs]


def rows(path):
    return pq.read_table(path).to_pylist()


def events(out):
    p = pathlib.Path(out) / "events.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []


def count(out, kind, after=0.0):
    return sum(1 for e in events(out) if e["event"] == kind and e["time"] > after)


def test_ids_equal_moto_tokenize_and_the_output_loads_as_a_dataset(models, tmp_path):
    model = models["latent_motion_tokenizer"]
    frames = tmp_path / "frames"
    frames.mkdir()
    ffmpeg("-i", VIDEOS[1], frames / "%06d.png")
    inputs = [*VIDEOS, frames]
    r = dataset.tokenize(inputs, model, STRIDE, tmp_path / "out", actors=2)
    assert r["done"] == 3 and r["errors"] == 0 and r["skipped"] == 0
    for inp in inputs:
        (v,) = [v for v in dataset.find_videos([inp])]
        got = rows(tmp_path / "out" / f"{v.key}.parquet")
        want = cli_ids(model, inp)
        assert [g["ids"] for g in got] == want, inp
        assert [(g["frame_from"], g["frame_to"]) for g in got] == [(k * STRIDE, (k + 1) * STRIDE) for k in range(len(want))]
        assert all(g["video"] == str(inp) and g["episode"] is None for g in got)
    schema = pq.read_schema(next((tmp_path / "out").glob("*.parquet")))
    assert str(schema.field("ids").type) == "list<element: uint8>"
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["stride"] == STRIDE and manifest["model_checksum"] == dataset.model_checksum(model)
    # Hugging Face datasets reads the folder as one table, in Moto-GPT's order per video.
    import datasets

    ds = datasets.load_dataset("parquet", data_files=str(tmp_path / "out" / "*.parquet"), split="train", cache_dir=str(tmp_path / "hf-cache"))
    assert ds.num_rows == sum(len(cli_ids(model, i)) for i in inputs)
    assert set(ds.column_names) == {"video", "episode", "frame_from", "frame_to", "ids"}


def kill_processes_mentioning(text, timeout=30.0):
    """SIGKILLs every process whose command line or environment mentions `text`, and waits."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        pids = []
        for d in pathlib.Path("/proc").iterdir():
            if not d.name.isdigit() or int(d.name) == os.getpid():
                continue
            try:
                blob = (d / "cmdline").read_bytes() + (d / "environ").read_bytes()
            except OSError:
                continue
            if text.encode() in blob:
                pids.append(int(d.name))
        if not pids:
            return
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        time.sleep(0.2)
    raise AssertionError(f"processes mentioning {text} outlived SIGKILL")


def test_a_killed_run_resumes_without_redoing_finished_videos(models, tmp_path):
    model = models["latent_motion_tokenizer"]
    # Six videos: the samples under several names.
    vids = []
    for k in range(3):
        for v in VIDEOS:
            p = tmp_path / "in" / f"{k}-{v.name}"
            p.parent.mkdir(exist_ok=True)
            shutil.copy(v, p)
            vids.append(p)
    out = tmp_path / "out"
    # The killed run starts a Ray of its own, under a temporary folder of its own, so that every
    # process of it can be found and stopped.
    # (Short: Ray's Unix socket paths live under it.)
    ray_tmp = pathlib.Path(tempfile.mkdtemp(prefix="rk", dir="/tmp"))
    cmd = [sys.executable, "-m", "moto_wgpu.dataset", "tokenize", "--model", str(model), "--stride", str(STRIDE), "--out", str(out), "--actors", "1", *map(str, vids)]
    child = subprocess.Popen(cmd, env={**os.environ, **ENV, "RAY_TMPDIR": str(ray_tmp)}, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while count(out, "video_done") < 1 and child.poll() is None and time.time() < deadline:
            time.sleep(0.1)
        assert count(out, "video_done") >= 1, f"the first run finished no video (exit {child.poll()})"
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
        child.wait()
        # Its workers outlive the driver for a while: stop them before the outputs are counted.
        kill_processes_mentioning(str(ray_tmp))
        shutil.rmtree(ray_tmp, ignore_errors=True)
    # Finished: the outputs in place (a run killed between a rename and its log line finished
    # that video too).
    finished = {p.stem for p in out.glob("*.parquet")}
    assert {e["key"] for e in events(out) if e["event"] == "video_done"} <= finished
    assert 1 <= len(finished) < len(vids), "the run ended before it was killed"
    t = time.time()
    r = dataset.tokenize(vids, model, STRIDE, out, actors=1)
    redone = {e["key"] for e in events(out) if e["event"] == "video_done" and e["time"] > t}
    assert redone.isdisjoint(finished) and len(redone) + len(finished) == len(vids)
    assert r["done"] == len(redone) and r["skipped"] == len(finished)
    # The resumed output equals a run from scratch.
    clean = tmp_path / "clean"
    dataset.tokenize(vids, model, STRIDE, clean, actors=1)
    for p in clean.glob("*.parquet"):
        assert rows(p) == rows(out / p.name), p.name
    # A third run redoes nothing and loads no model; a changed input is redone.
    t = time.time()
    assert dataset.tokenize(vids, model, STRIDE, out, actors=1)["skipped"] == len(vids)
    assert count(out, "model_loaded", t) == 0 and count(out, "video_done", t) == 0
    shutil.copy(VIDEOS[0], vids[1])
    t = time.time()
    r = dataset.tokenize(vids, model, STRIDE, out, actors=1)
    assert r["done"] == 1 and count(out, "video_done", t) == 1
    # Another stride is another output for every video.
    assert dataset.tokenize(vids, model, 3, out, actors=1)["done"] == len(vids)


def test_a_corrupt_video_is_recorded_and_the_job_goes_on(models, tmp_path):
    model = models["latent_motion_tokenizer"]
    bad = tmp_path / "cut.mp4"
    bad.write_bytes(VIDEOS[0].read_bytes()[: VIDEOS[0].stat().st_size // 2])
    r = dataset.tokenize([bad, VIDEOS[1]], model, STRIDE, tmp_path / "out", actors=1)
    assert r["errors"] == 1 and r["done"] == 1
    (err,) = [json.loads(l) for l in (tmp_path / "out" / "errors.jsonl").read_text().splitlines()]
    assert err["video"] == str(bad) and "cut.mp4" in err["error"]
    assert not list((tmp_path / "out").glob("cut-*.parquet"))


def ffmpeg(*args):
    subprocess.run(["ffmpeg", "-v", "error", "-nostdin", "-y", *map(str, args)], check=True, timeout=300)


def png_folder(video, lo, hi, dest):
    """Frames lo..hi of `video` decoded by ffmpeg to PNGs, the reference path."""
    tmp = dest.parent / f"{dest.name}-all"
    tmp.mkdir(parents=True)
    ffmpeg("-i", video, tmp / "%06d.png")
    dest.mkdir()
    for k, f in enumerate(sorted(tmp.iterdir())):
        if lo <= k < hi:
            shutil.copy(f, dest / f.name)
    return dest


def features(*cams):
    return {c: {"dtype": "video", "shape": [200, 200, 3], "names": ["height", "width", "channels"]} for c in cams} | {"action": {"dtype": "float32", "shape": [7]}}


def test_lerobot_v21_episodes_are_read_per_camera(models, tmp_path):
    model = models["latent_motion_tokenizer"]
    root = tmp_path / "ds21"
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "fps": 20, "chunks_size": 1000, "total_episodes": 2, "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4", "features": features("observation.images.top", "observation.images.wrist")}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps({"episode_index": e, "tasks": ["x"], "length": 10}) + "\n" for e in range(2)))
    clips = {("observation.images.top", 0): VIDEOS[1], ("observation.images.top", 1): VIDEOS[0], ("observation.images.wrist", 0): VIDEOS[0], ("observation.images.wrist", 1): VIDEOS[1]}
    for (cam, e), clip in clips.items():
        p = root / "videos" / "chunk-000" / cam / f"episode_{e:06d}.mp4"
        p.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(clip, p)
    for cam in ["observation.images.wrist", None]:
        out = tmp_path / f"out-{cam}"
        r = dataset.tokenize([root], model, STRIDE, out, actors=1, camera=cam)
        assert r["done"] == 2 and r["errors"] == 0
        for e in range(2):
            (p,) = out.glob(f"*episode_{e:06d}.parquet")
            got = rows(p)
            assert [g["ids"] for g in got] == cli_ids(model, clips[(cam or "observation.images.top", e)])
            assert all(g["episode"] == e for g in got)
    with pytest.raises(ValueError, match="no camera"):
        dataset.tokenize([root], model, STRIDE, tmp_path / "x", camera="observation.images.side")


def test_lerobot_v30_files_are_split_into_episodes_by_their_timestamps(models, tmp_path):
    import pyarrow as pa

    model = models["latent_motion_tokenizer"]
    root = tmp_path / "ds30"
    cam = "observation.images.top"
    video = root / "videos" / cam / "chunk-000" / "file-000.mp4"
    video.parent.mkdir(parents=True)
    # Two episodes in one AV1 file (LeRobot v3.0's default codec): the CALVIN clip forwards,
    # then backwards.
    clip = [v for v in VIDEOS if "task_ABC" in v.name][0]
    ffmpeg("-i", clip, "-filter_complex", "[0:v]split[a][b];[b]reverse[r];[a][r]concat=n=2:v=1", "-c:v", "libsvtav1", "-pix_fmt", "yuv420p", "-r", "20", video)
    n = int(subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries", "stream=nb_read_frames", "-of", "csv=p=0", video], capture_output=True, text=True, check=True).stdout)
    half = n // 2
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v3.0", "fps": 20, "chunks_size": 1000, "total_episodes": 2, "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "features": features(cam)}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    eps = {"episode_index": [0, 1], f"videos/{cam}/chunk_index": [0, 0], f"videos/{cam}/file_index": [0, 0], f"videos/{cam}/from_timestamp": [0.0, half / 20], f"videos/{cam}/to_timestamp": [half / 20, n / 20], "length": [half, n - half]}
    pq.write_table(pa.table(eps), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    out = tmp_path / "out"
    r = dataset.tokenize([root], model, STRIDE, out, actors=1)
    assert r["done"] == 2 and r["errors"] == 0
    for e, (lo, hi) in enumerate([(0, half), (half, n)]):
        (p,) = out.glob(f"*episode_{e:06d}.parquet")
        got = rows(p)
        assert [g["ids"] for g in got] == cli_ids(model, png_folder(video, lo, hi, tmp_path / f"ref{e}"))
        assert got[0]["frame_from"] == lo and got[0]["episode"] == e


def test_bad_arguments(models, tmp_path):
    with pytest.raises(ValueError, match="not a converted latent motion tokenizer"):
        dataset.tokenize(VIDEOS, models["moto_gpt_pretrained"], 1, tmp_path / "o")
    with pytest.raises(FileNotFoundError):
        dataset.tokenize([tmp_path / "nothing.mp4"], models["latent_motion_tokenizer"], 1, tmp_path / "o")
    with pytest.raises(ValueError, match="stride"):
        dataset.tokenize(VIDEOS, models["latent_motion_tokenizer"], 0, tmp_path / "o")
