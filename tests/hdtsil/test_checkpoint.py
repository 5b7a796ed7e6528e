"""RNG state capture and the checkpoint record."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hdtsil.state.checkpoint import (
    CHECKPOINT_VERSION,
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    numpy_rng_state,
    save_checkpoint,
    set_numpy_rng_state,
    set_torch_rng_state,
    torch_rng_state,
)


def test_rng_states_restore_exactly():
    rng = np.random.default_rng(3)
    rng.random(5)
    state = numpy_rng_state(rng)
    a = rng.random(7)
    other = np.random.default_rng(99)
    set_numpy_rng_state(other, state)
    np.testing.assert_array_equal(other.random(7), a)

    gen = torch.Generator().manual_seed(5)
    torch.rand(3, generator=gen)
    tstate = torch_rng_state(gen)
    b = torch.rand(4, generator=gen)
    gen2 = torch.Generator().manual_seed(0)
    set_torch_rng_state(gen2, tstate)
    assert torch.equal(torch.rand(4, generator=gen2), b)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _advanced(seed: int) -> np.random.Generator:
    """A generator part-way through its stream (a state other than the seed's)."""
    rng = np.random.default_rng(seed)
    rng.random(3)
    return rng


def _ckpt() -> Checkpoint:
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.ones(1, 3)).sum().backward()
    opt.step()
    return Checkpoint(
        config={"seed": 1},
        counters={"env_steps": 10},
        policy=net.state_dict(),
        optimizer=opt.state_dict(),
        torch_rng={"g": _gen(2).get_state()},
        numpy_rng={"r": numpy_rng_state(_advanced(4))},
        state={
            "arr": np.arange(5),
            "rng": numpy_rng_state(_advanced(8)),
            "keys": np.zeros((2,), dtype=np.dtype((np.void, 16))),
            "nested": [(1, None, b"x"), {3: 2.5}],
        },
        extra={"acc": 0.5},
    )


def test_checkpoint_round_trip(tmp_path):
    ckpt = _ckpt()
    save_checkpoint(tmp_path / "c.pt", ckpt)
    back = load_checkpoint(tmp_path / "c.pt")
    assert back.config == ckpt.config and back.counters == ckpt.counters
    assert back.extra == {"acc": 0.5} and back.version == CHECKPOINT_VERSION
    for k, v in ckpt.policy.items():
        assert torch.equal(back.policy[k], v)
    assert back.optimizer["param_groups"] == ckpt.optimizer["param_groups"]
    for i, moments in ckpt.optimizer["state"].items():  # step and both Adam moments
        assert back.optimizer["state"][i].keys() == moments.keys()
        for k, v in moments.items():
            assert torch.equal(back.optimizer["state"][i][k], v)
    assert torch.equal(back.torch_rng["g"], ckpt.torch_rng["g"])
    gen = torch.Generator()
    set_torch_rng_state(gen, back.torch_rng["g"])
    assert torch.equal(torch.rand(5, generator=gen), torch.rand(5, generator=_gen(2)))
    # The numpy generator states: the same bit generator, the same state, the same draws.
    assert back.numpy_rng == ckpt.numpy_rng
    rng = np.random.default_rng(0)
    set_numpy_rng_state(rng, back.numpy_rng["r"])
    np.testing.assert_array_equal(rng.random(5), _advanced(4).random(5))
    state = back.state
    np.testing.assert_array_equal(state["arr"], np.arange(5))
    assert state["arr"].dtype == np.arange(5).dtype and state["arr"].flags.writeable
    assert state["keys"].dtype == np.dtype((np.void, 16)) and state["keys"].shape == (2,)
    assert state["nested"] == [(1, None, b"x"), {3: 2.5}]
    rng = np.random.default_rng(0)
    set_numpy_rng_state(rng, state["rng"])
    np.testing.assert_array_equal(rng.random(5), _advanced(8).random(5))


def test_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(bad)
    ckpt = _ckpt()
    ckpt.version = CHECKPOINT_VERSION + 1
    save_checkpoint(tmp_path / "v.pt", ckpt)
    with pytest.raises(CheckpointError, match="version"):
        load_checkpoint(tmp_path / "v.pt")


def test_a_state_that_is_not_plain_data_is_refused_before_writing(tmp_path):
    ckpt = _ckpt()
    ckpt.state = {"collector": {"env": object()}}
    with pytest.raises(CheckpointError, match=r"checkpoint\.state\.collector\.env: cannot store"):
        save_checkpoint(tmp_path / "c.pt", ckpt)
    assert not (tmp_path / "c.pt").exists() and list(tmp_path.iterdir()) == []


def test_truncated_and_foreign_files_are_refused(tmp_path):
    ckpt = _ckpt()
    path = tmp_path / "c.pt"
    save_checkpoint(path, ckpt)
    data = path.read_bytes()
    for cut in (len(data) // 3, len(data) - 10):
        bad = tmp_path / f"cut{cut}.pt"
        bad.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=f"cut{cut}.pt"):
            load_checkpoint(bad)
    plain = tmp_path / "plain.pt"  # a torch file of plain data that is not a checkpoint
    torch.save({"weights": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="plain.pt: not an hdtsil checkpoint"):
        load_checkpoint(plain)
