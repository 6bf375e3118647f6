"""The artifact store (app.store) on both databases: what one process publishes, another with a directory of its
own reads back, byte for byte and checked; damage, absence and paths outside the store are refused."""

from __future__ import annotations

import json

import pytest
from conftest import make_settings
from sqlmodel import Session

from app.db import make_engine, upgrade
from app.models import Artifact
from app.store import ArtifactMissing, fetch, key_of, local, publish, publish_tree, restore_tree


@pytest.fixture
def two(db_url, data_dir, tmp_path):
    """(engine, writer's settings, reader's settings): one database, two artifact directories."""
    upgrade(db_url)
    engine = make_engine(db_url)
    yield engine, make_settings(db_url, data_dir, tmp_path / "w"), make_settings(db_url, data_dir, tmp_path / "r")
    engine.dispose()


def _state(n: int) -> str:
    return json.dumps({"config": {}, "state": {"wake": [{"index": i} for i in range(n)]}})


def test_a_published_file_is_read_back_elsewhere_with_its_bytes_and_a_republish_changes_nothing(two):
    engine, w, r = two
    f = w.traversal_dir(7) / "ckpt_0001.safetensors"
    f.parent.mkdir(parents=True)
    f.write_bytes(b"\x00weights\xff" * 1000)
    with Session(engine) as s:
        key = publish(s, w, f)
        s.commit()
    assert key == "traversals/t7/ckpt_0001.safetensors"
    got = fetch(engine, r, key)
    assert got == r.artifacts / key and got.read_bytes() == f.read_bytes()
    with Session(engine) as s:
        row = s.get(Artifact, key)
        created = row.created_at
        assert publish(s, w, f) == key
        s.commit()
        assert s.get(Artifact, key).created_at == created and row.size == 9_000
    # two writers of one new key at once (two workers that both built a pool): the second waits for the first's
    # commit and neither fails
    import threading

    g = w.data_dir / "pools" / "twice.npz"
    g.parent.mkdir(parents=True, exist_ok=True)
    g.write_bytes(b"pool" * 100)
    errors = []

    def second() -> None:
        try:
            with Session(engine) as s2:
                publish(s2, w, g)
                s2.commit()
        except Exception as e:  # reported below
            errors.append(e)

    try:
        with Session(engine) as s1:
            publish(s1, w, g)  # inserted, not committed: the second's insert waits on it
            t = threading.Thread(target=second)
            t.start()
            t.join(0.5)
            s1.commit()
        t.join(30)
        assert not t.is_alive() and not errors, errors
        with Session(engine) as s:
            assert s.get(Artifact, "pools/twice.npz").data == b"pool" * 100
    finally:
        g.unlink()


def test_damaged_stored_bytes_a_wrong_sha256_and_a_missing_key_are_refused_and_write_nothing(two):
    engine, w, r = two
    f = w.artifacts / "banks" / "bank-job1.safetensors"
    f.parent.mkdir(parents=True)
    f.write_bytes(b"bank")
    with Session(engine) as s:
        key = publish(s, w, f)
        s.commit()
    with pytest.raises(ValueError, match="damaged"):
        fetch(engine, r, key, sha256="0" * 64)
    with Session(engine) as s:
        row = s.get(Artifact, key)
        row.data = b"bonk"  # bytes changed under their sha256
        s.add(row)
        s.commit()
    with pytest.raises(ValueError, match="damaged"):
        fetch(engine, r, key)
    with pytest.raises(ArtifactMissing):
        fetch(engine, r, "banks/none.safetensors")
    assert not (r.artifacts / "banks").exists() or not any((r.artifacts / "banks").iterdir())
    assert fetch(engine, w, key) == f  # the writer's own copy is read where it is, unchanged


def test_a_row_from_before_the_store_names_a_local_file_and_keys_stay_inside_their_roots(two, tmp_path):
    engine, w, r = two
    old = tmp_path / "elsewhere.bin"
    old.write_bytes(b"x")
    assert fetch(engine, r, str(old)) == old  # an absolute path: read where it is
    with pytest.raises(ArtifactMissing, match="before the artifact store"):
        fetch(engine, r, str(tmp_path / "gone.bin"))
    with pytest.raises(ValueError, match="outside the artifact directory"):
        key_of(w, old)
    with pytest.raises(ValueError, match="not an artifact key"):
        local(r, "../../etc/passwd")
    pool = w.data_dir / "pools" / "x.npz"
    assert key_of(w, pool) == "pools/x.npz" and local(r, "pools/x.npz") == r.data_dir / "pools" / "x.npz"


def test_restoring_a_traversal_brings_missing_files_and_a_longer_state_but_keeps_a_local_state_ahead(two):
    engine, w, r = two
    src, dst = w.traversal_dir(3), r.traversal_dir(3)
    (src / "probes").mkdir(parents=True)
    (src / "ckpt_0000.safetensors").write_bytes(b"pi0")
    (src / "probes" / "probe_0000.npz").write_bytes(b"probe")
    (src / "state.json").write_text(_state(2))
    (src / ".state.123-4.tmp.json").write_text("half")  # a writer's temporary: never published
    with Session(engine) as s:
        keys = publish_tree(s, w, src)
        s.commit()
    assert keys == [
        "traversals/t3/ckpt_0000.safetensors",
        "traversals/t3/probes/probe_0000.npz",
        "traversals/t3/state.json",
    ]
    assert restore_tree(engine, r, dst) == 3
    assert (dst / "probes" / "probe_0000.npz").read_bytes() == b"probe" and json.loads((dst / "state.json").read_text())
    assert restore_tree(engine, r, dst) == 0  # up to date
    (dst / "state.json").write_text(_state(3))  # this machine went further than the store knows: kept
    assert restore_tree(engine, r, dst) == 0 and len(json.loads((dst / "state.json").read_text())["state"]["wake"]) == 3
    (src / "state.json").write_text(_state(5))  # another worker went further still: the store's wins
    with Session(engine) as s:
        publish_tree(s, w, src)
        s.commit()
    assert restore_tree(engine, r, dst) == 1 and len(json.loads((dst / "state.json").read_text())["state"]["wake"]) == 5
    assert sorted(p.name for p in dst.iterdir()) == ["ckpt_0000.safetensors", "probes", "state.json"]  # no leftovers


def test_a_local_run_of_a_stage_another_worker_recorded_gives_way_to_the_store_whole(two):
    """Worker M ran stage 1 and died before publishing it; N ran it again and recorded its own; the job comes back
    to M. M's checkpoint 1 has other bytes than the store's (the rows name N's), so the store wins for every file,
    state.json included though M's says more, and M's stage 2, built on its own stage 1, is removed: published
    later it would have replaced what the rows name."""
    engine, n_settings, m_settings = two
    n_dir, m_dir = n_settings.traversal_dir(4), m_settings.traversal_dir(4)
    for d, ck1 in ((n_dir, b"N's stage 1"), (m_dir, b"M's stage 1")):
        d.mkdir(parents=True)
        (d / "ckpt_0000.safetensors").write_bytes(b"pi_0")
        (d / "ckpt_0001.safetensors").write_bytes(ck1)
    (n_dir / "state.json").write_text(_state(2))
    (m_dir / "ckpt_0002.safetensors").write_bytes(b"M's stage 2, from its stage 1")
    (m_dir / "state.json").write_text(_state(3))
    with Session(engine) as s:
        publish_tree(s, n_settings, n_dir)
        s.commit()
    assert restore_tree(engine, m_settings, m_dir) == 3  # checkpoint 1 and state.json fetched, stage 2 removed
    assert (m_dir / "ckpt_0001.safetensors").read_bytes() == b"N's stage 1"
    assert len(json.loads((m_dir / "state.json").read_text())["state"]["wake"]) == 2
    assert sorted(p.name for p in m_dir.iterdir()) == ["ckpt_0000.safetensors", "ckpt_0001.safetensors", "state.json"]
    assert restore_tree(engine, m_settings, m_dir) == 0  # up to date
