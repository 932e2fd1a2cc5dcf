"""Moto robot-learning models on any GPU, in-process.

The Latent Motion Tokenizer (``Tokenizer``), the pre-trained Moto-GPT (``MotoGPT``) and the
fine-tuned policy (``Policy``) of the moto-wgpu engine, with numpy in and out. Models load from
folders made by ``convert`` (or ``moto convert``). Results equal the ``moto`` command's.

    import numpy as np, moto_wgpu as moto
    tok = moto.Tokenizer.load("models/lmt-calvin")
    ids = tok.tokenize(frames)            # uint8 (T, H, W, 3) -> int64 (T - 1, 8)
"""

from ._moto import Device, MotoGPT, Policy, Tokenizer, adapters, convert, inspect, read_frames

__all__ = ["Device", "MotoGPT", "Policy", "Tokenizer", "adapters", "convert", "inspect", "read_frames"]
