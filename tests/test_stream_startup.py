"""A 10⁹-sample epoch starts (and resumes near its end) without memory that grows with the epoch.

Checked in a subprocess under an address-space limit of its own warmed-up peak + 256 MiB, not with a timer: a
stream that materialised per-position arrays (8 bytes × 10⁹) would fail with MemoryError.
"""
from __future__ import annotations

from _memlimit import run_child
from _setmaker import key_index, make_set

_CHILD = r"""
from defm_data.stream import MixtureStream

a, b = sys.argv[1], sys.argv[2]
def mixture(epoch):
    return {"seed": 3, "epoch_samples": epoch, "sources": [{"name": "a", "path": a, "weight": 3},
                                                           {"name": "b", "path": b, "weight": 1}]}
small = MixtureStream(mixture(1000), index_cache=False, world_size=8, rank=5)
warm = [s["key"] for _, s in zip(range(40), small)]
limit_address_space(256 * 2**20)
big = MixtureStream(mixture(10**9), index_cache=False, world_size=8, rank=5)
first = [s["key"] for _, s in zip(range(40), big)]
state = dict(big.state_dict(), position=10**9 - 8 * 3)
late = MixtureStream(mixture(10**9), index_cache=False, world_size=8, rank=5)
late.load_state_dict(state)
tail = [s["key"] for s in late]
plan_src, plan_ids = big.plan(0, 5 + 8 * __import__("numpy").arange(40))
print(json.dumps({"len": len(big), "first": first, "tail": tail, "errors": big.errors,
                  "plan": [[int(s), int(i)] for s, i in zip(plan_src, plan_ids)]}))
"""


def test_a_billion_sample_epoch_starts_and_resumes_in_bounded_memory(tmp_path):
    a = make_set(tmp_path / "a", "a", [30, 20])
    b = make_set(tmp_path / "b", "b", [17])
    res = run_child(_CHILD, a, b)
    assert res["len"] == 10**9 // 8 and len(res["first"]) == 40 and len(res["tail"]) == 3
    assert not any(res["errors"].values())
    streamed = [[{"a": 0, "b": 1}[k.split("_")[0]], key_index(k)] for k in res["first"]]
    assert streamed == res["plan"]  # exactly what the plan says, position by position
