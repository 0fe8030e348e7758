"""`tandem check --report DIR`: report.html opened in headless Chromium (DevTools protocol).

Two real in-process runs of seed-delay-1s that `tandem check` judges differently (40 s:
consistent; 8 s: undetermined, too little of the error to call stability), each checked
with `--report DIR` and, separately, with `--json`. Each report.html is opened through
file:// in headless Chromium (`tests/browser.py`); on the page every image must have
loaded (complete, its natural size the size of the PNG file it was made from), the
verdict `tandem check --json` gives must be shown (rendered text, a visible element on
the first screen, not covered), every reason and note must be on the page, and the page
must report no console error, uncaught exception or failed request. A full-page
screenshot is written beside the report (DIR/screenshot.png). A control case breaks a
copy of a page (a corrupt image, a missing file, the verdict hidden) and checks that the
same inspection names each fault.

Skipped only when no Chromium binary is found (Debian: `apt-get install chromium`).
"""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.browser import CHROMIUM_NAMES, Chromium, Page, find_chromium

CHROMIUM = find_chromium()
NO_CHROMIUM = (
    f"no Chromium binary: $TANDEM_CHROMIUM={os.environ['TANDEM_CHROMIUM']!r} is not an "
    "executable on PATH"
    if os.environ.get("TANDEM_CHROMIUM")
    else f"no Chromium binary found (none of {', '.join(CHROMIUM_NAMES)} on PATH; "
    "Debian: apt-get install chromium)"
)
pytestmark = [
    pytest.mark.skipif(CHROMIUM is None, reason=NO_CHROMIUM),
    pytest.mark.timeout(180),
]

SCENARIO = "seed-delay-1s"
# case → duration (s) of the in-process run; the verdict `tandem check` gives it
CASES = {"full": (40.0, "consistent"), "short": (8.0, "undetermined")}
VERDICTS = ("consistent", "inconsistent", "undetermined")


def tandem(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", *argv],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels from a PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


@dataclass(frozen=True)
class Checked:
    """One run: its report folder, `tandem check --json`'s result, the --report run's exit."""

    report_dir: Path
    result: dict
    report_exit: int
    report_stdout: str


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    """case → Checked, each case run and checked on first use only (under pytest-xdist a
    worker that gets one case's test does not make the other's run)."""
    done: dict[str, Checked] = {}

    def get(case: str) -> Checked:
        if case not in done:
            done[case] = _run_and_check(case, tmp_path_factory.mktemp(f"report-{case}"))
        return done[case]

    return get


def _run_and_check(case: str, root: Path) -> Checked:
    duration_s = CASES[case][0]
    run_dir, report_dir = root / "run", root / "report"
    r = tandem(
        "run", SCENARIO, "--inprocess", "--duration", str(duration_s),
        "--out", str(run_dir), "--quiet",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    log = str(run_dir / "run.mcap")
    rep = tandem("check", log, "--report", str(report_dir))
    assert rep.returncode in (0, 1), rep.stderr  # a verdict, not bad input
    js = tandem("check", log, "--json")
    assert js.returncode == rep.returncode, js.stderr
    return Checked(report_dir, json.loads(js.stdout), rep.returncode, rep.stdout)


@pytest.fixture(scope="module")
def browser():
    with Chromium(CHROMIUM) as b:
        yield b


# One evaluation gathers what the page shows: every image's state and size, the
# rendered text, and the element that shows the verdict (a leaf whose text is one of
# the verdict words) with its box, style, and whether it is the topmost element there.
INSPECT_JS = """
(() => {
  const verdicts = VERDICTS;
  const images = [...document.images].map(i => {
    const r = i.getBoundingClientRect();
    return {alt: i.alt, complete: i.complete, natural: [i.naturalWidth, i.naturalHeight],
            shown: [r.width, r.height], right: r.right};
  });
  const leaves = [...document.body.querySelectorAll('*')].filter(
    e => e.childElementCount === 0 && verdicts.includes(e.textContent.trim()));
  const shown = leaves.map(e => {
    const r = e.getBoundingClientRect();
    const s = getComputedStyle(e);
    const hit = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);
    return {text: e.textContent.trim(), box: [r.left, r.top, r.width, r.height],
            visibility: s.visibility, opacity: Number(s.opacity), color: s.color,
            fontSize: s.fontSize, topmost: hit === e || e.contains(hit)};
  });
  return {title: document.title, text: document.body.innerText, images, verdicts: shown,
          viewport: [window.innerWidth, window.innerHeight]};
})()
""".replace("VERDICTS", json.dumps(VERDICTS))


def page_faults(page: Page, report_dir: Path, verdict: str, said: list[str]) -> list[str]:
    """What is wrong with the loaded report page, one line each (empty: nothing).

    verdict: what `tandem check --json` said; said: its reasons and notes, each of which
    must be in the page's rendered text.
    """
    s = page.evaluate(INSPECT_JS)
    faults = list(page.problems)
    pngs = sorted(p.name for p in report_dir.glob("*.png") if p.name != "screenshot.png")
    if sorted(i["alt"] for i in s["images"]) != pngs:
        faults.append(f"images on the page {[i['alt'] for i in s['images']]} != files {pngs}")
    for img in s["images"]:
        if not img["complete"] or img["natural"][0] <= 0:
            faults.append(f"image {img['alt']} did not load (natural size {img['natural']})")
            continue
        f = report_dir / img["alt"]
        if f.exists() and tuple(img["natural"]) != png_size(f):
            faults.append(f"image {img['alt']}: decoded {img['natural']} != file {png_size(f)}")
        if img["shown"][0] <= 0 or img["shown"][1] <= 0:
            faults.append(f"image {img['alt']} takes no space on the page ({img['shown']})")
        if img["right"] > s["viewport"][0]:
            faults.append(f"image {img['alt']} overflows the window (right edge {img['right']})")
    # the verdict: in the rendered text as the page words it, then as a visible element
    m = re.search(r"verdict\s+(\w+)", s["text"])
    if m is None or m.group(1) != verdict:
        faults.append(
            f"page text shows verdict {m.group(1) if m else None!r}, tandem check says {verdict!r}"
        )
    seen = [v for v in s["verdicts"] if v["text"] == verdict]
    if not seen:
        faults.append(f"no element shows the verdict {verdict!r}")
    for v in seen:
        _left, top, width, height = v["box"]
        if width <= 0 or height <= 0 or v["visibility"] != "visible" or v["opacity"] < 0.5:
            faults.append(f"the verdict element is not visible: {v}")
        elif top < 0 or top + height > s["viewport"][1]:
            faults.append(f"the verdict is not on the first screen (top {top} px)")
        elif not v["topmost"]:
            faults.append("the verdict element is covered by another element")
    others = {v["text"] for v in s["verdicts"]} - {verdict}
    if others:
        faults.append(f"the page also shows other verdicts: {sorted(others)}")
    faults += [f"not on the page: {line!r}" for line in said if line not in s["text"]]
    return faults


@pytest.mark.parametrize("case", list(CASES))
def test_report_page_loads_every_figure_and_shows_the_verdict(case, checked, browser):
    c = checked(case)
    verdict = c.result["verdict"]
    # the cases' verdicts differ (test below): the page shows what was computed, not a constant
    assert verdict == CASES[case][1], c.result["reasons"]
    assert c.report_exit == (0 if verdict == "consistent" else 1)
    assert re.search(rf"^verdict\s+{verdict}$", c.report_stdout, re.M), c.report_stdout
    page = browser.open((c.report_dir / "report.html").as_uri())
    said = [*c.result["reasons"], *c.result["notes"]]
    assert page_faults(page, c.report_dir, verdict, said) == []
    assert c.result["scenario"] in page.evaluate("document.title")
    shot = page.screenshot(c.report_dir / "screenshot.png")
    width, height = png_size(shot)
    # the whole page, beyond the window: its full height, the body's whole width
    doc = page.evaluate(
        "[document.body.getBoundingClientRect().right, document.documentElement.scrollHeight,"
        " window.innerHeight]"
    )
    assert width >= doc[0] and height == doc[1] > doc[2], (width, height, doc)


def test_the_cases_expect_different_verdicts():
    assert len({verdict for _, verdict in CASES.values()}) == len(CASES), CASES


def test_the_inspection_finds_a_broken_page(checked, browser, tmp_path):
    """A copy of a report with a corrupt image, a missing file and the verdict hidden."""
    c = checked("full")
    verdict = c.result["verdict"]
    for png in c.report_dir.glob("*.png"):
        (tmp_path / png.name).write_bytes(png.read_bytes())
    html = (c.report_dir / "report.html").read_text(encoding="utf-8")
    # the first image's data replaced with bytes that are not a PNG
    html, n = re.subn(r"base64,[A-Za-z0-9+/=]+", "base64,bm90IGEgcG5n", html, count=1)
    assert n == 1
    html = html.replace(
        "</body>", "<p><img alt='missing.png' src='missing.png'></p></body>"
    ).replace(f">{verdict}</b>", f" hidden>{verdict}</b>")
    (tmp_path / "report.html").write_text(html, encoding="utf-8")
    page = browser.open((tmp_path / "report.html").as_uri())
    faults = page_faults(page, tmp_path, verdict, ["a line the page does not have"])
    text = "\n".join(faults)
    assert "image error_envelope.png did not load" in text, faults
    assert "image missing.png did not load" in text, faults
    assert "request failed: net::ERR_FILE_NOT_FOUND" in text, faults
    assert "page text shows verdict" in text, faults
    assert "the verdict element is not visible" in text, faults
    assert "not on the page: 'a line the page does not have'" in text, faults
