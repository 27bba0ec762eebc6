"""The paper's mixture file parses, and its quotas are Table I's sizes."""
from __future__ import annotations

from pathlib import Path

import yaml

from defm_data.convert.engine import ConvertSpec, convert
from defm_data.stream.mixture import compute_quotas, parse_mixture

REPO = Path(__file__).resolve().parents[1]
TABLE_I = {"imagenet21k": 14.0, "sa1b": 11.0, "replica": 0.3, "hypersim": 0.07, "metagraspnet": 0.3,
           "tartanground": 5.6, "tartanair": 5.8, "shift": 0.9, "taskonomy": 4.0, "hm3d": 11.0, "arkitscenes": 3.0,
           "scannet": 0.4, "graspnet1b": 0.1, "sun3d": 0.5, "droid": 2.8, "grandtour": 0.2, "diml": 0.2,
           "drivingstereo": 0.18}


def test_defm60m_mixture_matches_table_one(tmp_path):
    data = yaml.safe_load((REPO / "manifests/defm-60m.yaml").read_text())
    assert {s["name"]: s["size_m"] for s in data["sources"]} == TABLE_I
    assert abs(sum(TABLE_I.values()) - 60.35) < 1e-9
    for s in data["sources"]:  # tiny stand-in sets where the real ones would be
        convert(ConvertSpec(source="synthetic", root=None, out=str(tmp_path / s["path"]), options={"count": 2}),
                progress=False)
    data["root"] = str(tmp_path)
    mix = parse_mixture(data, origin="defm-60m.yaml")
    assert len(mix.sources) == 18
    quotas = compute_quotas(mix, sizes=[2] * 18)  # weights are shares: quotas do not depend on the set sizes
    assert {s.name: q for s, q in zip(mix.sources, quotas)} == {k: int(round(v * 1e6)) for k, v in TABLE_I.items()}
