"""The report as a person sees it, in a real headless Chromium (playwright driving Debian's ``chromium``): it loads
from file:// with every network request blocked, logs no console error, decodes every image, shows the manifests'
numbers, prints, and leaves a screenshot.

Skipped (one line) only where no browser can be had; under CI (``CI`` set) a missing browser fails instead, since
``make install`` installs it there."""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest
import yaml

from _setmaker import make_set
from defm_data.curate.config import CurateConfig
from defm_data.curate.run import run_curate
from defm_data.eval.embed_store import embed_mixture
from defm_data.format.manifest import load_manifest
from defm_data.report.build import build_report

pytestmark = pytest.mark.timeout(120)

LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run"]


def _browser_or_skip() -> tuple[object, str]:
    """playwright's sync API and a Chromium executable, or a skip (a failure under CI) saying what is missing."""
    exe = os.environ.get("DEFM_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    missing = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing = "playwright is not installed (pip install -e '.[dev]')"
    if missing is None and not exe:
        missing = "no Chromium found (apt-get install -y chromium, or set DEFM_CHROMIUM)"
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser test: {missing}")
        pytest.skip(missing)
    return sync_playwright, exe  # type: ignore[return-value]


@pytest.fixture(scope="module")
def report(tmp_path_factory, synthetic_set) -> tuple[Path, dict[str, dict]]:
    d = tmp_path_factory.mktemp("browser")
    sets = {"synth": synthetic_set(d, "synth", 24, 7),
            "bad": make_set(d / "bad", "bad", [5, 4], extra_members={2: {"depth.zst": b"broken"}})}
    mix = d / "mix.yaml"
    mix.write_text(yaml.safe_dump({"sources": [{"name": k, "path": str(v), "weight": 1.0} for k, v in sets.items()]}))
    # a selection the real embed and curate made: its galleries must decode in the browser too
    embed_mixture(str(mix), "thumbnail", d / "emb", progress=False)
    run_curate(str(mix), str(d / "emb"), d / "sel", CurateConfig(dedup_eps=0.01, target_count=20), progress=False)
    out = d / "report.html"
    build_report(mix, out, samples=9, selection=d / "sel", progress=False)  # every sample of "bad"
    return out, {k: load_manifest(v) for k, v in sets.items()}


def test_the_report_in_a_real_browser(report, tmp_path):
    sync_playwright, exe = _browser_or_skip()
    out, manifests = report
    blocked, errors = [], []
    with sync_playwright() as p:  # type: ignore[operator]
        browser = p.chromium.launch(executable_path=exe, args=LAUNCH_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1366, "height": 900})
            page.set_default_timeout(10_000)

            def route(r):
                if r.request.url.startswith(("file:", "data:")):
                    r.continue_()
                else:
                    blocked.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: errors.append(f"failed: {r.url}")
                    if not r.url.startswith(("file:", "data:")) else None)
            page.goto(out.as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.alt])")
            text = {f: page.locator(f"#overview [data-field='{f}']").inner_text()
                    for f in ("num_samples", "num_shards", "total_bytes", "num_sources")}
            per_source = {name: {f: page.locator(f"section[data-source='{name}'] [data-field='{f}']").inner_text()
                                 for f in ("samples", "shards", "bytes")} for name in manifests}
            failed_tiles = page.locator("section[data-source='bad'] figure.failed").count()
            kept = page.locator("[data-field='selection_kept']").inner_text()
            shot = tmp_path / "report.png"
            page.screenshot(path=str(shot), full_page=True)
            page.emulate_media(media="print")
            pdf = page.pdf(path=str(tmp_path / "report.pdf"), format="A4")
        finally:
            browser.close()
    assert blocked == [] and errors == []
    assert len(images) >= 12 and all(ok and w > 0 for ok, w, _ in images), [i for i in images if not i[1]]

    def number(s: str) -> int:
        return int(re.match(r"[\d,]+", s.strip()).group(0).replace(",", ""))  # type: ignore[union-attr]

    assert number(text["num_sources"]) == 2
    assert number(text["num_samples"]) == sum(m["num_samples"] for m in manifests.values())
    assert number(text["num_shards"]) == sum(len(m["shards"]) for m in manifests.values())
    assert number(text["total_bytes"]) == sum(m["total_bytes"] for m in manifests.values())
    for name, m in manifests.items():
        got = {k: number(v) for k, v in per_source[name].items()}
        assert got == {"samples": m["num_samples"], "shards": len(m["shards"]), "bytes": m["total_bytes"]}
    assert failed_tiles == 1  # the sample that does not decode is shown as such
    assert number(kept) == 20 and sum(1 for *_, alt in images if alt.startswith(("kept, ", "dropped, "))) >= 8
    assert shot.stat().st_size > 20_000 and len(pdf) > 10_000
