"""Type stubs of the native module (``python/src/lib.rs``)."""

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

PathLike = Union[str, "os.PathLike[str]"]
Frame = Union[npt.NDArray[np.uint8], PathLike]
"""A uint8 (H, W, 3) array, or an image file."""
Frames = Union[npt.NDArray[np.uint8], Sequence[npt.NDArray[np.uint8]], PathLike, Sequence[PathLike]]
"""A uint8 (T, H, W, 3) array, a sequence of (H, W, 3) arrays, or paths: image files, a folder
of frames (sorted by name), a video (read with an ``ffmpeg`` on PATH)."""

class Device:
    """A GPU adapter opened once; models loaded with ``device=`` share it."""

    def __init__(self, adapter: Optional[str] = None) -> None:
        """``adapter`` as the CLI's ``--adapter`` (``"vulkan:llvmpipe"``, ``"discrete"``, a
        name substring); ``None`` picks the best adapter present. Raises RuntimeError when
        none is found."""
    @property
    def name(self) -> str:
        """The adapter's name, backend and kernel choices."""

class Tokenizer:
    """The Latent Motion Tokenizer of a converted folder."""

    @staticmethod
    def load(path: PathLike, device: Optional[Device] = None) -> "Tokenizer":
        """Loads a converted tokenizer folder; verifies its checksums."""
    def tokenize(self, frames: Frames, stride: int = 1) -> npt.NDArray[np.int64]:
        """Motion token ids, one row of ``query_num`` ids per consecutive pair of the kept
        frames (every ``stride``-th), int64 (pairs, query_num)."""
    def decode(self, frame: Frame, ids: Sequence[int]) -> npt.NDArray[np.uint8]:
        """The next frame predicted from ``frame`` and ``query_num`` ids, uint8 (S, S, 3)."""
    def imitate(self, demo_frames: Frames, new_frame: Frame) -> npt.NDArray[np.uint8]:
        """The demo's motion applied to ``new_frame``: uint8 (T, S, S, 3), the new frame
        first."""
    @property
    def config(self) -> Dict[str, Any]:
        """Every size and constant of the model (config.json's ``model``)."""

class MotoGPT:
    """A pre-trained Moto-GPT with the tokenizer that decodes its ids into frames."""

    @staticmethod
    def load(gpt_path: PathLike, tokenizer_path: PathLike, device: Optional[Device] = None) -> "MotoGPT":
        """Loads a converted Moto-GPT folder and a converted tokenizer folder."""
    def generate(
        self,
        frame: Frame,
        instruction: str,
        frames: int = 8,
        beam: Optional[int] = None,
        sample: bool = False,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        seed: int = 0,
        kv_cache: bool = True,
    ) -> Tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8]]:
        """Generates ``frames`` frames (at most 256): greedy by default, beam search with
        ``beam=K``, sampling with ``sample=True``. Returns (ids int64 (frames, ids per step),
        frames uint8 (frames, S, S, 3))."""
    def score(self, frames: Frames, instruction: str) -> Dict[str, Any]:
        """Teacher-forced log-likelihood of the motion in ``frames``: ``ids`` int64 and
        ``per_token`` float32 (pairs, ids per step), ``per_step`` float32 (pairs,), ``total``
        float."""

class Policy:
    """A fine-tuned Moto-GPT as a robot policy (the official evaluation wrapper's chunks,
    temporal ensemble and gripper mapping)."""

    @staticmethod
    def load(
        path: PathLike,
        chunk: Optional[int] = None,
        binary_gripper: bool = False,
        temporal_ensemble: bool = False,
        mlmp: int = 1,
        kv_cache: bool = True,
        device: Optional[Device] = None,
    ) -> "Policy":
        """``chunk``: actions a call keeps (default sequence_length x chunk_size of the
        model); ``binary_gripper``: the gripper mapped to +-1 (CALVIN); ``mlmp``: 1 (one
        pass, official) or 0 (latents decoded first, with the KV cache unless
        ``kv_cache=False``)."""
    def reset(self) -> None:
        """Starts a new episode: clears the queued actions and the temporal ensemble."""
    def select_action(self, observation: Mapping[str, Any]) -> npt.NDArray[np.float32]:
        """One action, float32 (action_dim,), per observation, as LeRobot's ``select_action``:
        a model call's actions are queued and served one per call; the call after the last
        runs the model again (every call with the temporal ensemble). ``observation`` holds
        ``"observation/image"`` (or ``"image"``), uint8 (H, W, 3), and ``"prompt"`` (or
        ``"task"``); a new prompt starts a new episode."""
    def predict_chunk(self, image: Frame, prompt: str) -> npt.NDArray[np.float32]:
        """One model call: float32 (actions_per_call, action_dim)."""
    @property
    def actions_per_call(self) -> int:
        """Rows one call returns: the chunk, or 1 with the temporal ensemble."""
    @property
    def action_dim(self) -> int: ...

def convert(
    official: PathLike,
    mae: PathLike,
    out: PathLike,
    t5: Optional[PathLike] = None,
    dtype: str = "f32",
    force: bool = False,
) -> Dict[str, Any]:
    """Converts an official Moto folder (config.yaml + pytorch_model.bin) with the HF MAE (and,
    for Moto-GPT, T5) folder into ``out``, atomically, as ``moto convert``. Returns ``kind``,
    ``tensors``, ``parameters`` and ``dropped``."""

def inspect(path: PathLike, verify: bool = False) -> str:
    """The report of ``moto inspect``; ``verify`` also checks each file's checksum (a mismatch
    raises ValueError)."""

def adapters() -> List[str]:
    """Every GPU adapter present, as ``moto info`` lists them."""

def read_frames(inputs: Union[PathLike, Sequence[PathLike]], stride: int = 1) -> npt.NDArray[np.uint8]:
    """Every ``stride``-th frame of the inputs (image files, folders of frames, videos) as uint8
    (T, H, W, 3), read as the CLI reads them; a video decoded only in part raises ValueError."""
