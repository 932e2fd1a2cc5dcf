#!/usr/bin/env python3
"""Minimal client for `moto serve` (the openpi websocket + msgpack protocol).

Needs only `pip install websockets msgpack numpy pillow`; no openpi install. Arrays travel as
openpi's msgpack_numpy does it: {b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": tuple}.

    python3 examples/policy_client.py --url ws://127.0.0.1:8000 --image frame.png --prompt "pick up the red block"
"""
import argparse
import time

import msgpack
import numpy as np
from PIL import Image
from websockets.sync.client import connect


def pack_array(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    return obj


def unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="ws://127.0.0.1:8000")
    ap.add_argument("--image", required=True, help="an RGB frame (any size: the server resizes)")
    ap.add_argument("--prompt", required=True)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--api-key", default=None)
    args = ap.parse_args()

    headers = {"Authorization": f"Api-Key {args.api_key}"} if args.api_key else None
    image = np.asarray(Image.open(args.image).convert("RGB"), dtype=np.uint8)
    with connect(args.url, additional_headers=headers, max_size=None) as ws:
        metadata = msgpack.unpackb(ws.recv())
        print("server metadata:", metadata)
        for step in range(args.steps):
            t0 = time.monotonic()
            ws.send(msgpack.packb({"observation/image": image, "prompt": args.prompt}, default=pack_array))
            reply = ws.recv()
            if isinstance(reply, str):
                raise RuntimeError(f"server error: {reply}")
            out = msgpack.unpackb(reply, object_hook=unpack_array)
            actions = out["actions"]
            print(f"step {step}: actions {actions.shape} {actions.dtype}, server {out['server_timing']}, "
                  f"round trip {1e3 * (time.monotonic() - t0):.1f} ms")
            print(np.array2string(actions, precision=4, suppress_small=True))
        ws.send(msgpack.packb({"reset": True}))
        ws.recv()


if __name__ == "__main__":
    main()
