"""The CNN encoder's forward and backward on Atari frames: NCHW against channels-last input,
and float32 against bfloat16 arithmetic.

``CNNEncoder.forward`` feeds its convolutions channels-last tensors; this times one
forward + backward of the Nature torso and its FC layer on a batch of 84x84x4 uint8 frames
three ways (NCHW, channels-last, channels-last under bfloat16 autocast as
``NetConfig.cnn_dtype="bfloat16"`` runs it), trials interleaved, one torch thread, and reports
how far bfloat16's parameter gradients are from float32's (relative norm of the difference,
per parameter). Results go to ``bench/results/cnn_encoder.json``::

    python bench/bench_cnn.py --batch 256 --trials 7
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from _common import write_record

from hdtsil.nets.encoders import CNNEncoder


def step(enc: CNNEncoder, frames: torch.Tensor, channels_last: bool, bf16: bool = False) -> float:
    """Seconds of one forward + backward (parameters' gradients) of the encoder's layers:
    channels-last is the encoder's own forward (in ``bf16``'s arithmetic, ``set_dtype``),
    NCHW the same layers fed the frames as they are."""
    enc.zero_grad(set_to_none=True)
    enc.set_dtype("bfloat16" if bf16 else "float32")
    t = time.perf_counter()
    if channels_last:
        out = enc(frames)
    else:
        out = enc.fc(enc.convs(frames.float() / 255.0))
    out.sum().backward()
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--trials", type=int, default=7)
    p.add_argument("--out", default="bench/results/cnn_encoder.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    enc = CNNEncoder((4, 84, 84), 512, "nature")
    frames = torch.randint(0, 256, (args.batch, 4, 84, 84), dtype=torch.uint8)
    variants = {"nchw": (False, False), "channels_last": (True, False),
                "channels_last_bfloat16": (True, True)}  # fmt: skip
    for cl, bf in variants.values():  # warm-up
        step(enc, frames, cl, bf)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.trials):
        for name, (cl, bf) in variants.items():
            times[name].append(step(enc, frames, cl, bf))
    grads = {}
    for bf in (False, True):
        step(enc, frames, True, bf)
        grads[bf] = [p.grad.clone() for p in enc.parameters()]
    grad_error = {
        name: round(float((g16 - g32).norm() / g32.norm()), 5)
        for (name, _), g32, g16 in zip(
            enc.named_parameters(), grads[False], grads[True], strict=True
        )
    }
    results = [
        {
            "input": k,
            "batch": args.batch,
            "trial_s": [round(v, 4) for v in vs],
            "best_s": round(min(vs), 4),
            "median_s": round(sorted(vs)[len(vs) // 2], 4),
        }
        for k, vs in times.items()
    ]
    speedup = results[0]["median_s"] / results[1]["median_s"]
    speedup_bf16 = results[1]["median_s"] / results[2]["median_s"]
    write_record(
        args.out,
        "CNN encoder forward + backward, Nature torso, 84x84x4 frames, one torch thread",
        results,
        load_before,
        median_speedup_channels_last=round(speedup, 3),
        median_speedup_bfloat16_over_channels_last=round(speedup_bf16, 3),
        bfloat16_gradient_relative_error=grad_error,
    )


if __name__ == "__main__":
    main()
