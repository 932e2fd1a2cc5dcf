"""Dataset-scale motion tokenization on Ray Data.

Inputs (video files, folders of frames, LeRobot v2.1 and v3.0 dataset folders) become a dataset
of videos (one LeRobot episode each); an actor pool, each actor holding one tokenizer, turns each
into one Parquet file of ``video``, ``episode``, ``frame_from``, ``frame_to``, ``ids``. A file is
written under a temporary name and renamed, and records the checksums of its input, of the model
and the stride: a rerun skips what is complete for the same inputs and redoes the rest, so a
killed run resumes. A video that cannot be read whole is recorded in ``errors.jsonl`` and the job
goes on. ``events.jsonl`` logs each model load and each video processed.

    python -m moto_wgpu.dataset tokenize --model DIR --stride N --out OUT INPUT...
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import pathlib
import sys
import time
from typing import Any, Dict, Iterable, List, Optional, Sequence

import numpy as np

VIDEO_EXT = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}
IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".gif", ".webp"}
FORMAT = "moto-tokens/1"


@dataclasses.dataclass(frozen=True)
class Video:
    """One unit of work: a video file (whole, or the frames of one episode), or a frame folder."""

    key: str
    """The output file's stem, unique within one job."""
    path: str
    """The video file or frame folder."""
    episode: int = -1
    """The LeRobot episode index, -1 for plain inputs."""
    frame_range: Optional[List[int]] = None
    """[from, to) frames of ``path`` holding the episode (LeRobot v3.0 files hold several)."""


def _short_hash(text: str) -> str:
    return hashlib.blake2b(text.encode(), digest_size=4).hexdigest()


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)


def _lerobot_videos(root: pathlib.Path, camera: Optional[str]) -> List[Video]:
    """The episodes of a LeRobot dataset folder, from its own metadata (meta/info.json)."""
    info = json.loads((root / "meta" / "info.json").read_text())
    version = str(info.get("codebase_version", ""))
    cameras = [k for k, f in info.get("features", {}).items() if f.get("dtype") == "video"]
    if not cameras:
        raise ValueError(f"{root}: the dataset has no video features")
    if camera is None:
        camera = cameras[0]
    elif camera not in cameras:
        raise ValueError(f"{root}: no camera {camera!r}; the dataset has {', '.join(cameras)}")
    fps = float(info["fps"])
    template = info["video_path"]
    name = _slug(root.name)
    out = []
    if version.startswith("v2"):
        # One file per episode: videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4
        chunk = int(info.get("chunks_size", 1000))
        for line in (root / "meta" / "episodes.jsonl").read_text().splitlines():
            if not line.strip():
                continue
            ep = int(json.loads(line)["episode_index"])
            rel = template.format(episode_chunk=ep // chunk, video_key=camera, episode_index=ep)
            out.append(Video(key=f"{name}-{_slug(camera)}-episode_{ep:06d}", path=str(root / rel), episode=ep))
    elif version.startswith("v3"):
        # Several episodes per file: videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4,
        # each episode's span in meta/episodes/*/*.parquet as timestamps; its frames are
        # round(from * fps) .. round(to * fps), as LeRobot's own tools take them.
        import pyarrow.parquet as pq

        files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise ValueError(f"{root}: no meta/episodes/*/*.parquet")
        for f in files:
            for ep in pq.read_table(f).to_pylist():
                c, i = ep[f"videos/{camera}/chunk_index"], ep[f"videos/{camera}/file_index"]
                rel = template.format(video_key=camera, chunk_index=c, file_index=i)
                span = [round(ep[f"videos/{camera}/from_timestamp"] * fps), round(ep[f"videos/{camera}/to_timestamp"] * fps)]
                out.append(Video(key=f"{name}-{_slug(camera)}-episode_{int(ep['episode_index']):06d}", path=str(root / rel), episode=int(ep["episode_index"]), frame_range=span))
    else:
        raise ValueError(f"{root}: LeRobot codebase version {version!r} is not supported (v2.1 and v3.0 are)")
    return out


def find_videos(inputs: Iterable[os.PathLike | str], camera: Optional[str] = None) -> List[Video]:
    """The units of work of ``inputs``: each video file, each folder of frames, each episode of
    a LeRobot dataset folder (``camera`` picks its video stream; default the first)."""
    out: List[Video] = []
    for p in map(pathlib.Path, inputs):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or folder")
        if (p / "meta" / "info.json").is_file():
            out.extend(_lerobot_videos(p, camera))
        elif p.is_dir():
            if not any(f.suffix.lower() in IMAGE_EXT for f in p.iterdir()):
                raise ValueError(f"{p}: neither a LeRobot dataset (meta/info.json) nor a folder of frames")
            out.append(Video(key=f"{_slug(p.name)}-{_short_hash(str(p.resolve()))}", path=str(p)))
        elif p.suffix.lower() in VIDEO_EXT:
            out.append(Video(key=f"{_slug(p.stem)}-{_short_hash(str(p.resolve()))}", path=str(p)))
        else:
            raise ValueError(f"{p}: not a video ({', '.join(sorted(VIDEO_EXT))}), a folder of frames or a LeRobot dataset")
    keys = [v.key for v in out]
    if len(set(keys)) != len(keys):
        raise ValueError("two inputs give the same output name; pass each input once")
    return out


def input_checksum(v: Video) -> str:
    """blake2b of the input's bytes (every frame file of a folder, in order) and its span."""
    h = hashlib.blake2b(digest_size=16)
    p = pathlib.Path(v.path)
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXT) if p.is_dir() else [p]
    for f in files:
        h.update(f.name.encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    h.update(json.dumps(v.frame_range).encode())
    return h.hexdigest()


def model_checksum(model: os.PathLike | str) -> str:
    """The model's identity: its config.json (sizes and the checksums of its files)."""
    return hashlib.blake2b(pathlib.Path(model, "config.json").read_bytes(), digest_size=16).hexdigest()


def _metadata(v: Video, inputs: str, model: str, stride: int) -> Dict[bytes, bytes]:
    return {b"moto.format": FORMAT.encode(), b"moto.input_checksum": inputs.encode(), b"moto.model_checksum": model.encode(), b"moto.stride": str(stride).encode(), b"moto.video": v.path.encode()}


def is_complete(path: pathlib.Path, expect: Dict[bytes, bytes]) -> bool:
    """Whether ``path`` is a finished output for exactly this input, model and stride."""
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path).metadata or {}
    except Exception:
        return False
    return all(meta.get(k) == val for k, val in expect.items())


def _ids_type(codebook: int):
    import pyarrow as pa

    return pa.uint8() if codebook <= 256 else pa.uint16()


def write_tokens(path: pathlib.Path, v: Video, ids: np.ndarray, stride: int, offset: int, codebook: int, metadata: Dict[bytes, bytes]) -> None:
    """One video's rows, written under a temporary name and renamed into place."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(ids)
    frames = offset + stride * np.arange(n + 1)
    table = pa.table(
        {
            "video": pa.array([v.path] * n, pa.string()),
            "episode": pa.array([v.episode if v.episode >= 0 else None] * n, pa.int64()),
            "frame_from": pa.array(frames[:-1], pa.int64()),
            "frame_to": pa.array(frames[1:], pa.int64()),
            "ids": pa.array([list(map(int, r)) for r in ids], pa.list_(_ids_type(codebook))),
        }
    ).replace_schema_metadata(metadata)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _event(out: pathlib.Path, **fields: Any) -> None:
    line = json.dumps({"time": time.time(), "pid": os.getpid(), **fields}) + "\n"
    with open(out / "events.jsonl", "a") as fh:
        fh.write(line)


class TokenizeVideos:
    """A Ray Data actor: one tokenizer, loaded at the first video that needs it, on the GPU Ray
    assigned to the actor (if any)."""

    def __init__(self, model: str, stride: int, out: str, model_sum: str):
        self.model, self.stride, self.out, self.model_sum = model, stride, pathlib.Path(out), model_sum
        self.tok = None

    def _tokenizer(self):
        if self.tok is None:
            import moto_wgpu

            device = None
            try:
                import ray

                gpus = ray.get_gpu_ids()
            except Exception:
                gpus = []
            if gpus:
                device = moto_wgpu.Device(f"discrete:#{int(gpus[0])}")
            self.tok = moto_wgpu.Tokenizer.load(self.model, device=device)
            _event(self.out, event="model_loaded", model=self.model, device=None if device is None else device.name)
        return self.tok

    def one(self, v: Video) -> Dict[str, Any]:
        import moto_wgpu

        dest = self.out / f"{v.key}.parquet"
        meta = _metadata(v, input_checksum(v), self.model_sum, self.stride)
        if is_complete(dest, meta):
            return {"key": v.key, "status": "skipped", "pairs": -1, "error": ""}
        tok = self._tokenizer()
        if v.frame_range is not None:
            lo, hi = v.frame_range
            frames = moto_wgpu.read_frames(v.path)
            if not 0 <= lo < hi <= len(frames):
                raise ValueError(f"{v.path}: episode {v.episode} spans frames {lo}..{hi}, the file has {len(frames)}")
            ids = tok.tokenize(frames[lo:hi], stride=self.stride)
            offset = lo
        else:
            ids = tok.tokenize(v.path, stride=self.stride)
            offset = 0
        write_tokens(dest, v, ids, self.stride, offset, tok.config["codebook_size"], meta)
        _event(self.out, event="video_done", key=v.key, pairs=len(ids))
        return {"key": v.key, "status": "done", "pairs": len(ids), "error": ""}

    def __call__(self, batch: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        rows = []
        for i in range(len(batch["key"])):
            span = batch["frame_range"][i]
            v = Video(key=str(batch["key"][i]), path=str(batch["path"][i]), episode=int(batch["episode"][i]), frame_range=None if span is None or len(span) == 0 else [int(x) for x in span])
            try:
                rows.append(self.one(v))
            except Exception as e:  # recorded, the job goes on
                rows.append({"key": v.key, "status": "error", "pairs": -1, "error": f"{type(e).__name__}: {e}"})
        return {k: np.array([r[k] for r in rows]) for k in ("key", "status", "pairs", "error")}


def _write_text(path: pathlib.Path, text: str) -> None:
    """Writes under a temporary name and renames, so that no reader sees half a file."""
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def tokenize(
    inputs: Sequence[os.PathLike | str],
    model: os.PathLike | str,
    stride: int,
    out: os.PathLike | str,
    actors: Optional[int] = None,
    address: Optional[str] = None,
    camera: Optional[str] = None,
) -> Dict[str, Any]:
    """Tokenizes every video of ``inputs`` with the tokenizer in ``model`` into ``out`` (one
    Parquet file per video, ``manifest.json``, ``errors.jsonl``). ``address="auto"`` joins a
    running Ray cluster; by default a local one starts on 127.0.0.1. ``actors`` defaults to
    one per GPU Ray sees, or one. Returns counts of ``done``, ``skipped``, ``errors`` and the
    ``pairs`` written."""
    import ray

    if stride < 1:
        raise ValueError("stride must be at least 1")
    model, out = str(model), pathlib.Path(out)
    config = json.loads(pathlib.Path(model, "config.json").read_text())
    if config.get("model", {}).get("kind") != "latent_motion_tokenizer":
        raise ValueError(f"{model}: not a converted latent motion tokenizer folder")
    videos = find_videos(inputs, camera)
    out.mkdir(parents=True, exist_ok=True)
    model_sum = model_checksum(model)
    _write_text(out / "manifest.json", json.dumps({"format": FORMAT, "model": model, "model_checksum": model_sum, "stride": stride, "config": config["model"], "videos": len(videos)}, indent=1) + "\n")
    started = False
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            # Room for the read tasks beside the actors, which take one CPU each.
            cpus = max(os.cpu_count() or 1, (actors or 1) + 1)
            ray.init(num_cpus=cpus, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
        started = True
    try:
        gpus = int(ray.cluster_resources().get("GPU", 0))
        actors = actors or max(gpus, 1)
        items = [dataclasses.asdict(v) for v in videos]
        for it in items:
            it["frame_range"] = it["frame_range"] or []
        ds = ray.data.from_items(items, override_num_blocks=max(1, min(len(items), 1000)))
        results = ds.map_batches(
            TokenizeVideos,
            fn_constructor_kwargs={"model": model, "stride": stride, "out": str(out), "model_sum": model_sum},
            batch_size=1,
            compute=ray.data.ActorPoolStrategy(size=actors),
            num_gpus=1 if gpus else 0,
            num_cpus=1,
        ).take_all()
    finally:
        if started:
            ray.shutdown()
    errors = [r for r in results if r["status"] == "error"]
    by_key = {v.key: v for v in videos}
    lines = [json.dumps({"key": r["key"], "video": by_key[r["key"]].path, "episode": by_key[r["key"]].episode, "error": r["error"]}) for r in errors]
    _write_text(out / "errors.jsonl", "".join(line + "\n" for line in lines))
    return {
        "done": sum(r["status"] == "done" for r in results),
        "skipped": sum(r["status"] == "skipped" for r in results),
        "errors": len(errors),
        "pairs": int(sum(int(r["pairs"]) for r in results if r["status"] == "done")),
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m moto_wgpu.dataset", description="Tokenize video datasets into latent motion tokens on Ray Data.")
    sub = ap.add_subparsers(dest="command", required=True)
    t = sub.add_parser("tokenize", help="one Parquet file of motion token ids per video")
    t.add_argument("--model", required=True, help="a converted latent motion tokenizer folder")
    t.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    t.add_argument("--out", required=True, help="output folder")
    t.add_argument("--actors", type=int, default=None, help="tokenizer actors (default: one per GPU, or one)")
    t.add_argument("--address", default=None, help="a running Ray cluster (`auto`); default: start a local one")
    t.add_argument("--camera", default=None, help="the LeRobot video stream (default: the first)")
    t.add_argument("inputs", nargs="+", help="video files, folders of frames, LeRobot dataset folders")
    a = ap.parse_args(argv)
    try:
        r = tokenize(a.inputs, a.model, a.stride, a.out, actors=a.actors, address=a.address, camera=a.camera)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(r))
    if r["errors"]:
        print(f"{r['errors']} video(s) could not be tokenized: see {pathlib.Path(a.out) / 'errors.jsonl'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
