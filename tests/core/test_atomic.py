"""atomic_path: the target is replaced whole or not at all."""

from __future__ import annotations

import numpy as np
import pytest

from curripo_core.atomic import atomic_path, atomic_write_text, temporaries
from curripo_core.config import PPOConfig
from curripo_core.policy import load_checkpoint, make_pi0, save_checkpoint


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "state.json"
    atomic_write_text(path, "old")
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_the_temporary_keeps_the_suffix_so_numpy_writes_where_it_is_told(tmp_path):
    path = tmp_path / "sub" / "pool.npz"
    with atomic_path(path) as tmp:
        assert tmp.suffix == ".npz" and tmp.parent == path.parent
        np.savez(tmp, a=np.arange(3))
    np.testing.assert_array_equal(np.load(path)["a"], np.arange(3))
    assert [p.name for p in path.parent.iterdir()] == ["pool.npz"]


def test_save_checkpoint_replaces_a_checkpoint_whole(tmp_path):
    path = tmp_path / "ckpt.safetensors"
    a, b = make_pi0(5, 2, PPOConfig(), 0), make_pi0(5, 2, PPOConfig(), 1)
    save_checkpoint(path, a, {"v": 1})
    save_checkpoint(path, b, {"v": 2})
    got, meta = load_checkpoint(path)
    np.testing.assert_array_equal(got.theta, b.theta)
    assert meta == {"v": 2} and [p.name for p in tmp_path.iterdir()] == ["ckpt.safetensors"]


def test_an_fsynced_write_lands_and_a_killed_writers_temporary_is_found(tmp_path):
    path = tmp_path / "state.npz"
    with atomic_path(path, fsync=True) as tmp:
        np.savez(tmp, a=np.arange(2))
    np.testing.assert_array_equal(np.load(path)["a"], np.arange(2))
    left = tmp_path / ".state.999-1.tmp.npz"  # what a SIGKILLed writer leaves behind
    left.write_bytes(b"half")
    (tmp_path / ".other.1-1.tmp.npz").write_bytes(b"not ours")
    assert temporaries(path) == [left]


def test_no_module_writes_a_file_in_place_but_through_atomic():
    """Every file the package writes lands whole (curripo_core.atomic); a plain write_text / write_bytes
    that a kill can truncate is allowed only into a temporary directory, named here."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    allowed = {"curripo_core/atomic.py", "app/simulate.py"}  # simulate: into its TemporaryDirectory
    found = []
    for path in sorted([*root.glob("curripo_core/**/*.py"), *root.glob("app/**/*.py")]):
        rel = path.relative_to(root).as_posix()
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"\.write_(text|bytes)\(", line) and rel not in allowed:
                found.append(f"{rel}:{i}: {line.strip()}")
    assert not found, "in-place writes:\n" + "\n".join(found)


def test_a_checkpoint_and_a_bank_saved_twice_are_the_same_bytes(tmp_path):
    """safetensors writes its metadata in a hash map's order (four saves of one policy gave four sha256s before
    atomic_save_safetensors sorted the header); equal contents must give equal bytes, and still load."""
    import torch

    from curripo_core.policy import ActorCritic, load_checkpoint, save_checkpoint
    from curripo_core.reward_bank import RewardBank, load_bank, save_bank

    p = ActorCritic(3, 1, hidden=4, seed=0)
    bank = RewardBank(2, 3, 1, hidden=8, seed=0)
    for i in range(3):
        save_checkpoint(tmp_path / f"c{i}.safetensors", p, {"wake_index": 7, "user": "a"})
        save_bank(tmp_path / f"b{i}.safetensors", bank, meta={"z": 1, "a": 2})
    for stem in ("c", "b"):
        assert len({(tmp_path / f"{stem}{i}.safetensors").read_bytes() for i in range(3)}) == 1
    q, meta = load_checkpoint(tmp_path / "c0.safetensors")
    assert meta == {"wake_index": 7, "user": "a"} and (q.theta == p.theta).all()
    b, _, bmeta = load_bank(tmp_path / "b0.safetensors")
    assert bmeta == {"z": 1, "a": 2} and all(torch.equal(x, y) for x, y in zip(b.weights, bank.weights))
