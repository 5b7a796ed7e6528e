"""The CNN encoder's torsos: chosen from the frame size, every task's images, clear errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from hdtsil.nets import CNNEncoder, NatureCNN, NetConfig, TrajectoryPolicy, make_encoder
from hdtsil.nets.encoders import CNN_TORSOS, min_frame_size, select_torso

torch.set_num_threads(1)


def _frames(shape: tuple[int, ...], n: int = 3, uint8: bool = True) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    if uint8:
        return torch.randint(0, 256, (n, *shape), generator=g, dtype=torch.uint8)
    return torch.rand(n, *shape, generator=g)


@pytest.mark.parametrize(
    ("shape", "torso", "flat"),
    [
        ((84, 84, 4), "nature", 64 * 7 * 7),  # Atari, channels-last
        ((13, 17, 3), "small", 64 * 4 * 6),  # Apple-Gold RGB map, one pixel per cell
        ((3, 13, 17), "small", 64 * 4 * 6),  # the same, channels-first
        ((7, 7, 3), "small", 64),  # the smallest frame any torso takes
        ((26, 34, 3), "small", 64 * 10 * 14),  # Apple-Gold rgb_scale=2
        ((39, 51, 3), "nature", 64 * 1 * 2),  # rgb_scale=3: the Nature torso fits
    ],
)
def test_cnn_torso_output_shape_and_finite_gradients(shape, torso, flat):
    enc = make_encoder("cnn", shape, NetConfig(cnn_units=16))
    assert isinstance(enc, CNNEncoder) and enc.torso == torso
    assert enc.fc[0].in_features == flat and enc.out_dim == 16
    frames = _frames(shape)
    out = enc(frames)
    assert out.shape == (3, 16) and torch.isfinite(out).all()
    (out.square().sum() + out.sum()).backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert enc.convs[0].weight.grad.abs().sum() > 0
    # uint8 frames are scaled by 1/255: the same as the float frames.
    torch.testing.assert_close(enc(frames), enc(frames.float() / 255.0))


def test_channels_last_and_first_give_the_same_features():
    last = CNNEncoder((13, 17, 3), units=8)
    first = CNNEncoder((3, 13, 17), units=8)
    first.load_state_dict(last.state_dict())
    frames = _frames((13, 17, 3))
    torch.testing.assert_close(first(frames.permute(0, 3, 1, 2)), last(frames))


def test_torso_selection_rule_and_minimum_sizes():
    assert min_frame_size("nature") == 36 and min_frame_size("small") == 7
    assert select_torso(84, 84) == "nature" and select_torso(36, 40) == "nature"
    assert select_torso(35, 84) == "small" and select_torso(7, 7) == "small"
    assert select_torso(84, 84, "small") == "small"  # forced
    assert set(CNN_TORSOS) == {"nature", "small"}
    assert CNNEncoder((84, 84, 4), 8, torso="small").torso == "small"
    assert make_encoder("cnn", (84, 84, 4), NetConfig(cnn_torso="small")).torso == "small"


def test_nature_cnn_keeps_its_torso_and_refuses_small_frames():
    assert NatureCNN((4, 84, 84), units=8).torso == "nature"
    with pytest.raises(ValueError, match=r"13x17 frame is too small for the nature torso"):
        NatureCNN((13, 17, 3))
    with pytest.raises(ValueError, match=r"too small for the nature torso \(nature >= 36x36\)"):
        make_encoder("cnn", (13, 17, 3), NetConfig(cnn_torso="nature"))


@pytest.mark.parametrize("shape", [(6, 6, 3), (3, 5, 40), (2, 2, 1)])
def test_frame_too_small_for_any_torso_is_a_clear_error(shape):
    with pytest.raises(ValueError, match=r"too small for the nature or small torso") as err:
        make_encoder("cnn", shape, NetConfig())
    assert "nature >= 36x36, small >= 7x7" in str(err.value)


def test_cnn_config_errors():
    with pytest.raises(ValueError, match="NetConfig.cnn_torso"):
        NetConfig(cnn_torso="resnet")
    with pytest.raises(ValueError, match="cnn torso 'resnet'"):
        CNNEncoder((13, 17, 3), torso="resnet")
    with pytest.raises(ValueError, match=r"\(C, H, W\) or \(H, W, C\)"):
        CNNEncoder((13, 17))


def test_policy_with_cnn_on_apple_gold_rgb_observations():
    """The policy's "cnn" encoder on the frames Apple-Gold renders with obs_type="rgb"."""
    import tasks

    env = tasks.get("apple_gold").make_env(obs_type="rgb")
    obs, _ = env.reset(seed=0)
    shape = tuple(obs.shape)
    assert obs.dtype == np.uint8 and len(shape) == 3 and shape[-1] == 3, shape
    cfg = NetConfig(encoder="cnn", embed_units=8, hidden_size=16, attention_units=8, cnn_units=16)
    pol = TrajectoryPolicy(3, gym.spaces.Discrete(5), obs_shape=shape, config=cfg)
    assert pol.encoder.torso == ("nature" if min(shape[:2]) >= 36 else "small")
    t, b = 2, 2
    frames = torch.from_numpy(obs).expand(t, b, *shape).contiguous()
    out = pol(
        frames,
        torch.rand(t, b, 3),
        torch.rand(t, b, 4, 3),
        torch.ones(t, b, 4, dtype=torch.bool),
        torch.zeros(t, b, dtype=torch.bool),
        pol.initial_state(b),
    )
    out.value.sum().backward()
    assert out.value.shape == (t, b)
    assert torch.isfinite(pol.encoder.convs[0].weight.grad).all()
    env.close()


def test_cnn_bfloat16_features_and_gradients_stay_float32_and_near_float32s():
    torch.manual_seed(0)
    enc = CNNEncoder((84, 84, 4), units=16, torso="nature")
    frames = torch.randint(0, 256, (32, 84, 84, 4), dtype=torch.uint8)

    def run(dtype):
        enc.set_dtype(dtype)
        enc.zero_grad(set_to_none=True)
        out = enc(frames)
        (out * torch.linspace(-1, 1, 16)).sum().backward()
        return out.detach(), [p.grad.clone() for p in enc.parameters()]

    out32, g32 = run("float32")
    out16, g16 = run("bfloat16")
    assert out16.dtype == torch.float32 and all(g.dtype == torch.float32 for g in g16)
    assert not torch.equal(out16, out32)  # the arithmetic did change
    assert float((out16 - out32).norm() / out32.norm()) < 0.02
    for a, b in zip(g32, g16, strict=True):
        assert float((a - b).norm() / a.norm()) < 0.05
    assert run("float32")[0].equal(out32)  # switching back restores the float32 path exactly
    with pytest.raises(ValueError, match="float16"):
        enc.set_dtype("float16")
    with pytest.raises(ValueError, match="cnn_dtype"):
        NetConfig(cnn_dtype="float16")
    assert make_encoder("cnn", (84, 84, 4), NetConfig(cnn_dtype="bfloat16")).compute_dtype == (
        "bfloat16"
    )


@pytest.mark.parametrize("native", [True, False])
def test_auto_dtype_is_bfloat16_only_with_bfloat16_instructions(monkeypatch, native):
    import hdtsil.nets.encoders as encoders

    monkeypatch.setattr(encoders, "native_bfloat16", lambda: native)
    enc = make_encoder("cnn", (84, 84, 4), NetConfig(cnn_dtype="auto"))
    assert enc.compute_dtype == ("bfloat16" if native else "float32")


def test_native_bfloat16_reads_the_cpu_flags(monkeypatch, tmp_path):
    import builtins

    from hdtsil import runtime

    real_open = builtins.open

    def fake(flags: str):
        path = tmp_path / "cpuinfo"
        path.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")

        def opener(name, *a, **k):
            return real_open(path if name == "/proc/cpuinfo" else name, *a, **k)

        return opener

    for flags, want in (("fpu sse avx2", False), ("avx2 avx512f avx512_bf16", True),
                        ("amx_tile amx_bf16", True)):  # fmt: skip
        runtime.native_bfloat16.cache_clear()
        monkeypatch.setattr(builtins, "open", fake(flags))
        assert runtime.native_bfloat16() is want
        monkeypatch.setattr(builtins, "open", real_open)
    runtime.native_bfloat16.cache_clear()
