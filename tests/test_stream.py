"""MixtureStream: quotas, schedule, permutations, ranks/workers, exact resume, corrupt data, safety."""
from __future__ import annotations

import json
import os
import pickle
import tarfile
from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from _setmaker import key_index, make_set
from defm_data.stream import (FeistelPermutation, MixtureError, MixtureStream, PassOrder, Schedule, StreamError,
                              compute_quotas, largest_remainder, load_mixture)
from defm_data.stream.plan import draws_to_samples

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sets")
    make_set(d / "big", "big", [40, 3, 57, 20])  # uneven shards, 120 samples
    make_set(d / "mid", "mid", [25, 25])  # 50
    make_set(d / "tiny", "tiny", [7])  # 7: exhausted many times per epoch
    return d


def mix(sets: Path, epoch_samples: int = 301, **extra) -> dict:
    return {"seed": 11, "epoch_samples": epoch_samples, "sources": [
        {"name": "big", "path": str(sets / "big"), "weight": 5.8},
        {"name": "mid", "path": str(sets / "mid" / "manifest.json"), "weight": 2.0},
        {"name": "tiny", "path": str(sets / "tiny"), "weight": 1.0}], **extra}


def stream(sets: Path, tmp_path: Path, **kw) -> MixtureStream:
    m = kw.pop("mixture", None) or mix(sets, kw.pop("epoch_samples", 301))
    return MixtureStream(m, index_cache=tmp_path / "ixcache", **kw)


def ids(samples) -> list[tuple[str, int]]:
    return [(s["source"], key_index(s["key"])) for s in samples]


# ------------------------------------------------------------------------------------------------- mixture

def test_largest_remainder_and_caps(sets):
    assert largest_remainder(1000, [Fraction(5.8), Fraction(1), Fraction(0.3)]) == [817, 141, 42]
    assert largest_remainder(3, [Fraction(1)] * 2) == [2, 1]  # tie → the source listed first
    m = load_mixture({"seed": 0, "epoch_samples": 1000, "sources": [
        {"name": "a", "path": str(sets / "big"), "weight": 5.8},
        {"name": "b", "path": str(sets / "mid"), "weight": 1.0, "cap": 100},
        {"name": "c", "path": str(sets / "tiny"), "weight": 0.3}]})
    # b's exact share 140.8 > cap → 100; 900 re-split 5.8 : 0.3 = 855.74 / 44.26 → 856 / 44
    assert compute_quotas(m, [120, 50, 7]) == [856, 100, 44]
    m2 = load_mixture({"sources": [{"name": "a", "path": str(sets / "big"), "weight": 1},
                                   {"name": "t", "path": str(sets / "tiny"), "repeat": 2.5}]})
    assert compute_quotas(m2, [120, 7]) == [120, 18]  # default epoch = 120 + round(2.5 * 7)
    with pytest.raises(MixtureError, match="cannot fill"):
        compute_quotas(load_mixture({"epoch_samples": 50, "sources": [
            {"name": "a", "path": str(sets / "big"), "weight": 1, "cap": 10}]}), [120])


def test_mixture_errors_name_the_problem(sets, tmp_path):
    good = {"name": "a", "path": str(sets / "big"), "weight": 1}
    cases = [({"sources": [{**good, "repeat": 1}]}, "exactly one of"),
             ({"sources": [{**good, "wieght": 1}]}, "unknown keys"),
             ({"sources": [good, good]}, "duplicate name"),
             ({"sources": [{**good, "path": str(tmp_path / "nope")}]}, "does not exist"),
             ({"sources": [{**good, "weight": -1}]}, ">= 0"),
             ({"sources": []}, "non-empty list"),
             ({"sources": [good], "epochs": 3}, "unknown keys")]
    for cfg, msg in cases:
        with pytest.raises(MixtureError, match=msg):
            load_mixture(cfg)
    (tmp_path / "notaset").mkdir()
    with pytest.raises(MixtureError, match="no manifest.json"):
        load_mixture({"sources": [{**good, "path": str(tmp_path / "notaset")}]})


def test_yaml_relative_paths(sets, tmp_path):
    proj = tmp_path / "proj"
    make_set(proj / "sets" / "s1", "s1", [5])
    (proj / "manifests").mkdir()
    y = proj / "manifests" / "m.yaml"
    y.write_text("root: ..\nseed: 2\nsources:\n  - {name: s1, path: sets/s1, weight: 1}\n")
    m = load_mixture(y)
    assert m.sources[0].paths == ((proj / "sets" / "s1").resolve(),) and m.seed == 2
    y2 = proj / "sets" / "m2.yaml"  # no root: relative to the file's own folder
    y2.write_text("sources:\n  - {name: s1, path: [s1/manifest.json], weight: 1}\n")
    assert load_mixture(y2).sources[0].paths == ((proj / "sets" / "s1").resolve(),)
    # the demo mixture: valid YAML, three sources under demo_out/sets, resolved against the repo root
    demo = yaml.safe_load((REPO / "manifests" / "demo.yaml").read_text())
    assert demo["root"] == ".." and [s["name"] for s in demo["sources"]] == ["tabletop", "rooms", "outdoor"]
    assert all(s["path"] == f"demo_out/sets/{s['name']}" for s in demo["sources"])


# ------------------------------------------------------------------------------------------------- plan

@pytest.mark.parametrize("n", [1, 2, 3, 5, 64, 1000, 4097])
def test_feistel_is_a_bijection(n):
    p = FeistelPermutation(n, key=123)
    out = p(np.arange(n))
    assert sorted(out.tolist()) == list(range(n))
    assert np.array_equal(out, FeistelPermutation(n, key=123)(np.arange(n)))
    if n >= 64:
        assert not np.array_equal(out, FeistelPermutation(n, key=124)(np.arange(n)))
        assert abs(np.corrcoef(np.arange(n), out)[0, 1]) < 0.2  # not close to the identity


def test_schedule_exact_quotas_and_windows():
    quotas = [58000, 10000, 3000, 29000]
    sch = Schedule(quotas, seed=0, epoch=0)
    src, k = sch.locate(np.arange(sum(quotas)))
    p = np.asarray(quotas) / sum(quotas)
    for s, q in enumerate(quotas):
        assert np.array_equal(k[src == s], np.arange(q))  # every draw once, in order
        c = np.concatenate([[0], np.cumsum(src == s)])
        for win in (100, 2000, 5000):  # any window: within 3 samples of the exact share (i.i.d.: ~±100)
            assert np.abs(c[win:] - c[:-win] - win * p[s]).max() <= 3.0
    # pure function: any subset of positions, in any order, gives the same answer
    pos = np.random.default_rng(0).choice(sum(quotas), 500, replace=False)
    s2, k2 = Schedule(quotas, seed=0, epoch=0).locate(pos)
    assert np.array_equal(s2, src[pos]) and np.array_equal(k2, k[pos])
    s3, _ = Schedule(quotas, seed=0, epoch=1).locate(np.arange(1000))
    assert not np.array_equal(s3, src[:1000])


@pytest.mark.parametrize("block", [None, 10])
def test_passes_draw_without_replacement(block):
    counts = [40, 3, 57, 20]
    order = PassOrder(5, 0, counts, block=block)
    n = sum(counts)
    for p in range(3):
        got = order.ids(p, np.arange(n))
        assert sorted(got.tolist()) == list(range(n))
    assert not np.array_equal(order.ids(0, np.arange(n)), order.ids(1, np.arange(n)))
    # quota 250 of a 120-sample source over two epochs: draws continue across epochs, every 120 consecutive
    # draws of the run form one pass
    quotas = [250]
    allids = np.concatenate([draws_to_samples([order], quotas, e, np.zeros(250, np.int64), np.arange(250))
                             for e in range(2)])
    for p in range(4):
        assert sorted(allids[p * n:(p + 1) * n].tolist()) == list(range(n))
    assert np.array_equal(PassOrder(5, 0, counts, shuffle=False).ids(0, np.arange(n)), np.arange(n))
    if block:  # block mode: draws stay inside windows of `block` samples of the shuffled shard order
        seq = order.ids(0, np.arange(n))
        layout_counts = [len(set(seq[i:i + block].tolist())) for i in range(0, n, block)]
        assert all(c == min(block, n - i * block) for i, c in enumerate(layout_counts))


# ------------------------------------------------------------------------------------------------- stream

def test_stream_deterministic_proportions_and_content(sets, tmp_path):
    a = list(stream(sets, tmp_path))
    b = list(stream(sets, tmp_path))
    assert ids(a) == ids(b) and len(a) == 301
    assert ids(list(stream(sets, tmp_path, seed=12))) != ids(a)
    st = stream(sets, tmp_path)
    assert Counter(s["source"] for s in a) == dict(zip(st.names, st.quotas))
    assert st.quotas == [198, 69, 34]  # 198.39, 68.41, 34.20: the spare unit to .41
    for s in a:
        assert s["key"].startswith(s["source"] + "_") and s["meta"]["source"] == s["source"]
        i = key_index(s["key"])
        assert np.isclose(s["depth"][1, 1], (1000 + i) / 1000.0)  # the decoded frame is the keyed sample
        assert set(s) == {"key", "depth", "meta", "source"}
    # within one pass of a source (its first N draws) no sample repeats
    big = [i for src, i in ids(a) if src == "big"][:120]
    assert len(set(big)) == 120


def test_transform_and_per_source_factory(sets, tmp_path):
    m = mix(sets)
    m["sources"][2]["transform"] = {"scale": 100.0}
    st = MixtureStream(m, index_cache=tmp_path / "c", transform=lambda s: ("base", s["source"]),
                       transform_factory=lambda opt: (lambda s: ("tiny", opt["scale"])))
    out = Counter(list(st))
    assert out == {("base", "big"): 198, ("base", "mid"): 69, ("tiny", 100.0): 34}


def test_simulated_ranks_disjoint_equal_and_cover(sets, tmp_path):
    world = 3
    full = stream(sets, tmp_path, mixture=mix(sets, epoch_samples=170), rank=0, world_size=1)
    src, sid = full.plan(0, np.arange(170))
    per_rank = [ids(stream(sets, tmp_path, mixture=mix(sets, epoch_samples=170), rank=r, world_size=world))
                for r in range(world)]
    assert [len(x) for x in per_rank] == [56, 56, 56]  # 170 // 3, the last 2 positions dropped on every rank
    for r, got in enumerate(per_rank):  # round-robin over the global plan
        assert got == [(full.names[s], int(i)) for s, i in zip(src[r:168:world], sid[r:168:world])]
    flat = [x for r in per_rank for x in r]
    assert len(set(flat)) == len(flat) - sum(c - 1 for c in Counter(flat).values())
    big = [x for x in flat if x[0] == "big"]  # 112 < 120: the first pass, so no big sample twice across ranks
    assert len(big) == len(set(big))


def test_exact_resume_in_process(sets, tmp_path):
    ref = ids(stream(sets, tmp_path))
    st = stream(sets, tmp_path)
    it = iter(st)
    head = [next(it) for _ in range(137)]
    state = json.loads(json.dumps(st.state_dict()))  # JSON-safe, small
    assert state["position"] == 137 and state["epoch"] == 0 and len(json.dumps(state)) < 600
    st2 = stream(sets, tmp_path)
    st2.load_state_dict(state)
    assert ids(head) + ids(list(st2)) == ref
    assert st2.epoch == 1 and st2.position == 0  # the epoch advanced at its end
    e1 = ids(list(st2))
    st3 = stream(sets, tmp_path, epoch=1)
    assert ids(list(st3)) == e1 != ref


def test_other_world_size_continues_without_loss_or_duplicates(sets, tmp_path):
    m = mix(sets, epoch_samples=200)
    plan_src, plan_id = stream(sets, tmp_path, mixture=m).plan(0, np.arange(200))
    want = Counter(zip(plan_src.tolist(), plan_id.tolist()))
    names = ["big", "mid", "tiny"]
    got: Counter = Counter()
    states = []
    for r in range(2):  # world 2: each rank takes 31 samples, then the job is checkpointed
        st = stream(sets, tmp_path, mixture=m, rank=r, world_size=2)
        it = iter(st)
        got.update((names.index(s), i) for s, i in ids([next(it) for _ in range(31)]))
        states.append(st.state_dict())
    assert states[0] == states[1] and states[0]["position"] == 62
    for r in range(3):  # resumed on 3 ranks
        st = stream(sets, tmp_path, mixture=m, rank=r, world_size=3)
        st.load_state_dict(states[0])
        assert len(st) == 66 and st.remaining == 46
        got.update((names.index(s), i) for s, i in ids(list(st)))
    missing = want - got
    assert sum(missing.values()) == (200 - 62) % 3 and not (got - want)  # only the dropped tail


def _stagger(worker_id: int) -> None:
    """Worker 1 starts late (as spawn workers on a busy node do): it must still read its own batches."""
    if worker_id == 1:
        import time

        time.sleep(0.5)


def test_dataloader_workers_order_and_exact_resume(sets, tmp_path):
    ref = ids(stream(sets, tmp_path))[:300]  # 301 positions; batch 4 → 75 full batches + 1 sample
    st = stream(sets, tmp_path)
    loader = st.loader(batch_size=4, num_workers=2, collate_fn=lambda b: ids(b), worker_init_fn=_stagger)
    assert len(loader) == 76
    got = []
    for i, batch in enumerate(loader):
        got += batch
        if i == 9:
            state = loader.state_dict()
            break
    assert got == ref[:40] and state["position"] == 40
    st2 = stream(sets, tmp_path)
    st2.load_state_dict(state)
    rest = [x for b in st2.loader(batch_size=4, num_workers=2, collate_fn=lambda b: ids(b)) for x in b]
    assert got + rest == ids(stream(sets, tmp_path))
    assert st2.epoch == 1 and st2.position == 0


_SPAWN_EXIT = """
import atexit, gc, sys
from defm_data.stream import MixtureStream

def check():  # registered before the loader exists, so it runs after the stream's exit hook (last in, first out)
    (it,) = [o for o in gc.get_objects() if type(o).__name__ == "_MultiProcessingDataLoaderIter"]
    print("workers shut down:", bool(it._shutdown) and not any(w.is_alive() for w in it._workers))

if __name__ == "__main__":  # (spawned workers import this file too)
    atexit.register(check)
    stream = MixtureStream(sys.argv[1], index_cache=False)
    loader = stream.loader(batch_size=2, num_workers=1, multiprocessing_context="spawn", collate_fn=list)
    batches = iter(loader)  # a global: alive until the interpreter exits, as a training loop's iterator is
    next(batches)
"""


def test_a_spawned_loader_alive_at_exit_shuts_its_workers_down(sets, tmp_path):
    """torch does not stop a loader's workers once the interpreter has begun to exit (a training run ends with
    its loader's iterator still held), and spawned workers' queues can then leave "leaked semaphore" warnings;
    the stream's exit hook stops them the normal way first."""
    import subprocess
    import sys

    script = tmp_path / "spawn_exit.py"
    script.write_text(_SPAWN_EXIT)
    r = subprocess.run([sys.executable, str(script), str(sets / "mid")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "workers shut down: True" in r.stdout, r.stdout + r.stderr
    assert "leaked semaphore" not in r.stderr and "resource_tracker" not in r.stderr, r.stderr


def test_persistent_workers_follow_set_epoch(sets, tmp_path):
    st = stream(sets, tmp_path, epoch_samples=40)
    loader = st.loader(batch_size=5, num_workers=2, persistent_workers=True, collate_fn=lambda b: ids(b))
    epochs = []
    for e in range(2):
        st.set_epoch(e)
        epochs.append([x for b in loader for x in b])
    want = [ids(list(stream(sets, tmp_path, epoch_samples=40, epoch=e))) for e in range(2)]
    assert epochs == want and epochs[0] != epochs[1]


def test_state_from_another_mixture_is_refused(sets, tmp_path):
    state = stream(sets, tmp_path).state_dict()
    with pytest.raises(StreamError, match="different mixture"):
        stream(sets, tmp_path, seed=99).load_state_dict(state)
    with pytest.raises(StreamError, match="different mixture"):
        stream(sets, tmp_path, epoch_samples=300).load_state_dict(state)


# ------------------------------------------------------------------------------------------------- errors

def _member_offset(shard: Path, name: str) -> int:
    with tarfile.open(shard) as tf:
        return tf.getmember(name).offset_data


def test_corrupt_samples_are_skipped_counted_and_substituted(tmp_path):
    d = make_set(tmp_path / "bad", "bad", [30, 30])
    rows = pq.read_table(d / "index.parquet").to_pylist()
    by_key = {r["key"]: r for r in rows}
    s0, s1 = d / "bad-0000-0000.tar", d / "bad-0001-0000.tar"
    raw = bytearray(s0.read_bytes())
    z = _member_offset(s0, "bad_000005.depth.zst")
    raw[z:z + 4] = b"\x00\x00\x00\x00"  # zstd magic gone: undecodable depth member
    h = by_key["bad_000009"]["offset"]
    raw[h + 3] ^= 0xFF  # a flipped byte in a tar header: checksum mismatch
    s0.write_bytes(bytes(raw))
    cut = by_key["bad_000050"]["offset"] + 700
    s1.write_bytes(s1.read_bytes()[:cut])  # truncated tar: samples 50..59 are gone
    m = {"seed": 1, "epoch_samples": 60, "sources": [{"name": "bad", "path": str(d), "weight": 1}]}
    st = MixtureStream(m, index_cache=False, shuffle=False)
    out = list(st)
    assert len(out) == 60  # same count as an intact set: substitutes, no hang
    bad = {5, 9} | set(range(50, 60))
    assert [key_index(s["key"]) for s in out[:5]] == [0, 1, 2, 3, 4]
    assert not bad & {key_index(s["key"]) for s in out}
    e = st.errors
    assert e["corrupt_sample"] >= 1 and e["corrupt_tar"] >= 1 and e["truncated_shard"] >= 10
    assert e["substituted"] == 12
    assert st.state_dict()["errors"] == e
    assert [s["key"] for s in MixtureStream(m, index_cache=False, shuffle=False)] == [s["key"] for s in out]
    with pytest.raises(StreamError, match="max_errors"):
        list(MixtureStream(m, index_cache=False, shuffle=False, max_errors=3))


class _Payload:
    """Unpickling this creates the file at ``path`` (what a malicious shard member would do)."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_pickle_payload_is_never_executed(tmp_path):
    probe = tmp_path / "probe_ran"
    pickle.loads(pickle.dumps(_Payload(str(probe))))  # the payload is live: loading it has the side effect
    assert probe.exists()
    marker = tmp_path / "payload_ran"
    evil = pickle.dumps(_Payload(str(marker)))
    d = make_set(tmp_path / "evil", "evil", [6], extra_members={i: {"pyd": evil, "pth": evil, "pickle": evil}
                                                                 for i in range(6)})
    with tarfile.open(d / "evil-0000-0000.tar") as tf:
        assert "evil_000002.pyd" in tf.getnames()
    st = MixtureStream({"sources": [{"name": "evil", "path": str(d), "weight": 1}]}, index_cache=False)
    out = list(st)
    assert len(out) == 6 and all(set(s) == {"key", "depth", "meta", "source"} for s in out)
    assert not marker.exists() and sum(st.errors.values()) == 0


# ------------------------------------------------------------------------------------------------- 2 processes

def _ddp_worker(rank: int, world: int, init: str, m: dict, cache: str, out: str) -> None:
    import datetime

    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=60))
    st = MixtureStream(m, index_cache=cache)  # rank/world from torch.distributed
    batches, seen = 0, []
    for batch in st.loader(batch_size=8, num_workers=0, collate_fn=lambda b: [(s["source"], s["key"]) for s in b]):
        t = torch.ones(1)
        dist.all_reduce(t)  # a DDP step: hangs if one rank has more batches than the other
        batches += 1
        seen += batch
    n = torch.tensor([batches])
    dist.all_reduce(n, op=dist.ReduceOp.MAX)
    Path(out, f"rank{rank}.json").write_text(json.dumps({"batches": batches, "max": int(n), "rank": st.rank,
                                                         "world": st.world_size, "seen": seen}))
    dist.destroy_process_group()


def test_two_process_gloo_disjoint_equal_batches(sets, tmp_path):
    m = mix(sets, epoch_samples=173)  # odd: one position dropped; uneven shards
    torch.multiprocessing.spawn(_ddp_worker, args=(2, f"file://{tmp_path / 'init'}", m, str(tmp_path / "c"),
                                                   str(tmp_path)), nprocs=2, join=True)
    res = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert [(r["rank"], r["world"]) for r in res] == [(0, 2), (1, 2)]
    assert res[0]["batches"] == res[1]["batches"] == res[0]["max"] == 11  # 86 samples → 11 batches each
    a, b = ({tuple(x) for x in r["seen"]} for r in res)
    assert len(res[0]["seen"]) == len(res[1]["seen"]) == 86
    big_a = {x for x in a if x[0] == "big"}
    big_b = {x for x in b if x[0] == "big"}
    assert not big_a & big_b  # big's quota (114) < its size (120): one pass, no sample on both ranks
    local = MixtureStream(m, index_cache=tmp_path / "c", rank=1, world_size=2)
    assert [(s["source"], s["key"]) for s in local] == [tuple(x) for x in res[1]["seen"]]


def test_env_rank_world(monkeypatch, sets, tmp_path):
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "4")
    st = stream(sets, tmp_path)
    assert (st.rank, st.world_size, len(st)) == (2, 4, 75)
    monkeypatch.delenv("RANK")
    assert stream(sets, tmp_path).world_size == 1
    assert os.environ.get("RANK") is None


@pytest.mark.parametrize("fmt", [tarfile.GNU_FORMAT, tarfile.PAX_FORMAT, tarfile.USTAR_FORMAT])
def test_tar_member_parsing_long_names_and_formats(fmt):
    import io

    from defm_data.stream.tario import parse_sample

    # > 100 bytes: GNU longname entries, pax path records, or (ustar) the name split into prefix + name
    key = "k" * 120 if fmt != tarfile.USTAR_FORMAT else "k" * 60
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=fmt) as tf:
        for ext, data in (("json", b"{}"), ("depth.zst", b"\x01\x02"), ("pyd", b"evil"), ("__meta__", b"x")):
            name = f"{'d' * 80}/{key}.{ext}" if fmt == tarfile.USTAR_FORMAT else f"{key}.{ext}"
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    raw = buf.getvalue()
    end = raw.rfind(b"evil") + 512  # the range up to the end of the pyd member's padded data
    got_key, members = parse_sample(raw[: end - end % 512], frozenset({"json", "depth.zst"}), "mem")
    assert got_key == key and members == {"json": b"{}", "depth.zst": b"\x01\x02"}
    bad = bytearray(raw)
    bad[100] ^= 0x01  # inside the first header's mode field: checksum mismatch
    from defm_data.format.record import SampleError

    with pytest.raises(SampleError) as e:
        parse_sample(bytes(bad[:1024]), frozenset({"json"}), "mem")
    assert e.value.reason == "corrupt_tar"


def test_long_keys_stream(tmp_path):
    name = "a_source_name_long_enough_that_keys_exceed_the_hundred_byte_tar_name_field_of_ustar_headers_xx"
    d = make_set(tmp_path / "long", name, [4, 3])
    out = list(MixtureStream(d, index_cache=False))
    assert sorted(key_index(s["key"]) for s in out) == list(range(7)) and len(out[0]["key"]) > 100
