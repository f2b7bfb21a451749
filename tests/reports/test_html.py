"""``lt3d report``: the self-contained HTML report and its Markdown twin (issue 7 item 4).

The world (``report_world``) is benchmarked twice with the real report writer; each run's own
page is rendered when the run ends, from the report stage's shared folder (issue 16 item 1).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from datetime import UTC, datetime
from html.parser import HTMLParser
from itertools import combinations
from pathlib import Path
from typing import Any

import cv2
import pytest
from typer.testing import CliRunner

from lt3d.io.store import Store
from lt3d.metrics.breakdowns import distance_bins
from lt3d.metrics.presets import load_preset
from lt3d.pipeline.registry import Registry
from lt3d.reports.html import NO_ABLATION, SECTIONS, SIMULATED, write_report
from lt3d.reports.plots import overlaps

sys.path.insert(0, str(Path(__file__).parent))
from report_world import EMPTY_GROUP, METHODS, build_report_store

CHROMIUM = Path("/usr/bin/chromium")
IMG_RE = re.compile(r'<img src="data:image/png;base64,[A-Za-z0-9+/=]+"')


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("report_world")
    w = build_report_store(tmp)
    w["paths"] = w["pages"][w["run_id"]]  # the first run's own page
    return w


class _Sections(HTMLParser):
    """Section id -> (h2 text, number of <img>, text content); table id -> rows of cells."""

    def __init__(self) -> None:
        super().__init__()
        self.sections: dict[str, dict[str, Any]] = {}
        self.tables: dict[str, list[list[str]]] = {}
        self.facts: dict[str, dict[str, str]] = {}
        self.figures: list[dict[str, Any]] = []
        self.banners: list[str] = []
        self._sec: str | None = None
        self._tag: list[str] = []
        self._table: str | None = None
        self._row: list[str] | None = None
        self._dt = ""
        self._banner = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self._tag.append(tag)
        if tag == "section":
            self._sec = str(a["id"])
            self.sections[self._sec] = {"h2": "", "imgs": 0, "text": ""}
            self.facts[self._sec] = {}
        elif tag == "div" and "banner" in (a.get("class") or ""):
            self._banner = True
            self.banners.append("")
        elif tag == "figure":
            self.figures.append({"section": self._sec, "id": a.get("id"),
                                 "layout": json.loads(a["data-layout"])
                                 if a.get("data-layout") else None, "img": {}})
        elif tag == "img" and self._sec:
            self.sections[self._sec]["imgs"] += 1
            if self.figures:
                self.figures[-1]["img"] = a
        elif tag == "dt":
            self._dt = ""
        elif tag == "table":
            ident = a.get("id") or ""
            self._table = ident.removeprefix("table-") or None
            if self._table:
                self.tables[self._table] = []
        elif tag == "tr" and self._table:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._row.append("")

    def handle_endtag(self, tag: str) -> None:
        if self._tag:
            self._tag.pop()
        if tag == "div":
            self._banner = False
        if tag == "section":
            self._sec = None
        elif tag == "table":
            self._table = None
        elif tag == "tr" and self._row is not None and self._table:
            self.tables[self._table].append(self._row)
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._banner:
            self.banners[-1] += data
        if self._sec is None:
            return
        if self._tag and self._tag[-1] == "dt":
            self._dt += data
        elif self._tag and self._tag[-1] == "dd":
            self.facts[self._sec][self._dt] = self.facts[self._sec].get(self._dt, "") + data
        sec = self.sections[self._sec]
        if self._tag and self._tag[-1] == "h2":
            sec["h2"] += data
        sec["text"] += data
        if self._row is not None and self._tag and self._tag[-1] in ("td", "th"):
            self._row[-1] += data


def _parse(text: str) -> _Sections:
    p = _Sections()
    p.feed(text)
    return p


def _pct(v: float) -> str:
    return f"{100 * v:.1f}" if math.isfinite(v) else "n/a"


def test_sections_images_and_text(world: dict[str, Any]) -> None:
    text = world["paths"].html.read_text()
    p = _parse(text)
    assert list(p.sections) == [sid for sid, _ in SECTIONS]
    for sid, title in SECTIONS:
        sec = p.sections[sid]
        assert sec["h2"] == title
        assert sec["imgs"] >= 1, sid  # every section has a figure in this world
    assert len(IMG_RE.findall(text)) == text.count("<img ")
    assert "http://" not in text and "https://" not in text
    assert "<link" not in text and " src=\"data:image/png" in text
    # No ablation file: the section says so and shows the run's own methods.
    assert NO_ABLATION in p.sections["ablation"]["text"]
    assert [r[0] for r in p.tables["ablation"][1:]] == ["LiDAR only", "+ MMF", "+ MMLF"]
    assert p.sections["distance-visibility"]["imgs"] == 2  # AP by distance, recall by visibility
    assert p.sections["confusion"]["imgs"] == 3  # one per superclass
    # The gallery: examples with both a camera image and a BEV.
    assert p.sections["gallery"]["imgs"] >= 2
    assert "relabelled by mmlf" in p.sections["gallery"]["text"]


def _metric(metrics: list[dict[str, Any]], method: str, preset: str, metric: str,
            group: str | None = None, lca: int | None = None) -> float:
    got = [m["value"] for m in metrics if m["method"] == method and m["metric"] == metric
           and m["group_name"] == group and m["lca"] == lca and m["preset"] == preset
           and m["class_name"] is None]
    assert len(got) == 1, (method, preset, metric, group, lca)
    return float(got[0])


def _expected_methods(store: Path, run_id: str) -> list[list[str]]:
    """The method table from the registry: both presets, n/a for the group without GT."""
    metrics = Registry(store).metrics(run_id).to_pylist()

    def group(m: str, g: str, lca: int = 0) -> str:
        return "n/a" if g == EMPTY_GROUP else _pct(_metric(metrics, m, "lt3d", "group_map", g,
                                                           lca))

    return [[m, SIMULATED, *(group(m, g) for g in ("All", "Many", "Medium", "Few")),
             group(m, "All", 1), group(m, "All", 2), _pct(_metric(metrics, m, "lt3d", "nds")),
             _pct(_metric(metrics, m, "nuscenes", "map", lca=0)),
             _pct(_metric(metrics, m, "nuscenes", "nds"))] for m in sorted(METHODS)]


def test_method_table_matches_registry(world: dict[str, Any]) -> None:
    p = _parse(world["paths"].html.read_text())
    head, *rows = p.tables["methods"]
    assert head == ["method", "detections", "All", "Many", "Medium", "Few", "mAP_H LCA1",
                    "mAP_H LCA2", "NDS", "nuScenes mAP", "nuScenes NDS"]
    assert rows == _expected_methods(world["store"], world["run_id"])
    # The group without GT: the devkit's mean says 0, the table says n/a.
    metrics = Registry(world["store"]).metrics(world["run_id"]).to_pylist()
    assert _metric(metrics, "mmlf", "lt3d", "group_map", EMPTY_GROUP, 0) == 0.0
    # The header names the run and its recorded facts.
    header = p.sections["method-table"]["text"]
    run = Registry(world["store"]).run(world["run_id"])
    for fact in (run["run_id"], run["config_hash"], run["code_version"], "synth", "mini_val",
                 *json.loads(run["detector_keys"]).values()):
        assert fact in header
    assert len(p.tables["stages"]) == 1 + len(run["stages"])


def _ended(run: dict[str, Any]) -> str:
    return run["ended_at"].isoformat(timespec="seconds")


def test_each_run_has_its_own_page_with_its_real_status(world: dict[str, Any]) -> None:
    """The page of a finished run shows its status and end time; a cached re-run gets its
    own page (its stages all cached), and the shared folder describes no run."""
    reg = Registry(world["store"])
    for rid in (world["run_id"], world["run_b"]):
        run = reg.run(rid)
        assert run["status"] == "completed" and run["ended_at"] is not None
        page = world["pages"][rid]
        assert run["report_path"] == str(page.html)
        p = _parse(page.html.read_text())
        facts = p.facts["method-table"]
        assert facts["run id"] == rid
        assert facts["status"] == "completed"
        assert facts["ended"] == _ended(run)
        assert facts["started"] == run["started_at"].isoformat(timespec="seconds")
        slots = {r[2]: r[3] for r in p.tables["stages"][1:]}
        assert slots == {s["slot"]: s["status"] for s in run["stages"]}
        md = page.markdown.read_text()
        assert "- **status**: `completed`" in md and f"- **ended**: `{_ended(run)}`" in md
    b = reg.run(world["run_b"])
    assert {s["status"] for s in b["stages"]} == {"cached"}
    assert world["run_id"] not in world["pages"][world["run_b"]].html.read_text()
    assert world["run_b"] not in world["pages"][world["run_id"]].html.read_text()
    shared = (world["shared"] / "report.html").read_text()
    assert world["run_id"] not in shared and world["run_b"] not in shared
    assert "<dt>status</dt>" not in shared and "describes no run" in shared
    # both pages come from the one shared folder: the same figures
    fa = sorted(world["pages"][world["run_id"]].figures_dir.iterdir())
    assert [f.name for f in fa] == sorted(f.name for f in (world["shared"] / "figures").iterdir())


def test_simulated_banner_and_marks(world: dict[str, Any]) -> None:
    p = _parse(world["paths"].html.read_text())
    assert len(p.banners) == 1 and p.banners[0].startswith(f"{SIMULATED}: ")
    for name in ("sim-lidar", "sim-camera-2d", "sim-camera-3d"):
        assert name in p.banners[0]
    assert [r[1] for r in p.tables["methods"][1:]] == [SIMULATED] * len(METHODS)
    assert world["paths"].markdown.read_text().count(f"> **{SIMULATED}**") == 1


def _distance_labels(ranges: dict[str, float]) -> list[str]:
    bins = sorted({b for r in ranges.values() for b in distance_bins(r)},
                  key=lambda b: (math.isinf(b[1]), b))
    return [("all" if math.isinf(hi) else f"{lo:g}-{hi:g} m") for lo, hi in bins]


def test_distance_bins_cover_each_class_range(world: dict[str, Any]) -> None:
    ranges = load_preset("lt3d").class_range()
    p = _parse(world["paths"].html.read_text())
    labels = _distance_labels(ranges)
    assert labels[-2:] == ["40-50 m", "all"] and max(ranges.values()) == 50.0
    table = p.tables["distance"]
    assert [r[0] for r in table[1:]] == labels
    per_class = p.tables["distance-classes"]
    assert per_class[0] == ["class", "range (m)", *labels]
    gt_in_range = 0
    for row in per_class[1:]:
        cls, rng = row[0], ranges[row[0]]
        assert row[1] == f"{rng:g}"
        for label, cell in zip(labels[:-1], row[2:-1], strict=True):
            lo = float(label.split("-")[0])
            assert (cell == "-") == (lo >= rng), (cls, label, cell)
        gt_in_range += sum(1 for c in row[2:-1] if c not in ("-", "n/a"))
    assert gt_in_range > 0
    # every evaluated GT box is in one finite bin: the bins' GT counts add up to the whole
    counts = {r[0]: int(r[2]) for r in table[1:]}
    assert sum(v for k, v in counts.items() if k != "all") == counts["all"] > 0
    assert counts["30-40 m"] + counts["40-50 m"] > 0  # what the old 30 m cut-off left out


def test_markdown_twin(world: dict[str, Any]) -> None:
    md = world["paths"].markdown.read_text()
    headings = re.findall(r"^## (.+)$", md, flags=re.M)
    assert headings == [title for _, title in SECTIONS]
    refs = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", md)
    html_text = world["paths"].html.read_text()
    assert len(refs) == html_text.count("<img ")
    for ref in refs:
        f = world["paths"].markdown.parent / ref
        assert f.is_file() and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert world["paths"].figures_dir == world["paths"].markdown.parent / "figures"
    assert NO_ABLATION in md


def _files(root: Path) -> dict[str, bytes]:
    """The report's content (its file record, ``.files.json``, holds times: not content)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "screenshot.png" and not p.name.startswith(".")}


def test_same_inputs_same_bytes(world: dict[str, Any], tmp_path: Path) -> None:
    a = write_report(world["store"], world["run_id"], tmp_path / "a")
    rid, other = world["run_id"], world["run_b"]
    prefix = rid[:next(k for k in range(1, len(rid) + 1) if not other.startswith(rid[:k]))]
    b = write_report(world["store"], prefix, tmp_path / "b")  # a unique id prefix
    fa, fb = _files(a.html.parent), _files(b.html.parent)
    assert fa == fb
    # the page rendered when the run ended, from the shared folder, has the same bytes
    assert fa == _files(world["paths"].html.parent)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left


def test_ablation_file_is_shown(world: dict[str, Any], tmp_path: Path) -> None:
    path = world["store"] / "ablation" / f"{world['run_id']}.json"
    rows = [{"name": n, "method": "mmlf", "params": {}, "all": 0.5 + i / 100, "many": 0.6,
             "medium": 0.4, "few": 0.3, "map_h_lca1": 0.55, "map_h_lca2": 0.56, "nds": 0.5}
            for i, n in enumerate(("LiDAR only", "+ MMF", "+ MMLF", "+ calibration",
                                   "+ probabilistic fusion"))]
    cells = [{"detector": d, "matching": m, "method": "x", "all": 0.25, "many": 0.5,
              "medium": 0.125, "few": 0.0625}
             for d in ("2D", "3D") for m in ("image-plane IoU", "3D centre distance")]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))
    try:
        without_grid = write_report(world["store"], world["run_id"], tmp_path / "r0")
        path.with_name(f"{path.stem}-grid.json").write_text(json.dumps(cells))
        paths = write_report(world["store"], world["run_id"], tmp_path / "r")
    finally:
        shutil.rmtree(path.parent)
    assert "matching-grid" not in _parse(without_grid.html.read_text()).tables
    p = _parse(paths.html.read_text())
    table = p.tables["ablation"]
    assert [r[0] for r in table[1:]] == [r["name"] for r in rows]
    assert table[5][1] == "54.0"  # 100 * (0.5 + 4 / 100)
    assert NO_ABLATION not in p.sections["ablation"]["text"]
    grid = p.tables["matching-grid"]
    assert [tuple(r[:2]) for r in grid[1:]] == [(c["detector"], c["matching"]) for c in cells]
    # Few has no GT in this world: its figures are undefined, whatever the file says
    assert grid[1][3:] == ["25.0", "50.0", "12.5", "n/a"]
    assert [r[4] for r in table[1:]] == ["n/a"] * len(rows)
    assert [r[3] for r in table[1:]] == ["40.0"] * len(rows)


def test_running_run_without_breakdowns(world: dict[str, Any], tmp_path: Path) -> None:
    """A run as the pipeline's report stage sees it (not finished) and evaluations without
    breakdowns: the facts come from the evaluations and the sections say what is missing."""
    store = tmp_path / "store"
    shutil.copytree(world["store"], store)
    for f in sorted((store / "evaluations").glob("*/breakdown_*.parquet")):
        f.unlink()
    reg = Registry(store)
    rid = "r20261213T130000-def456"
    reg.start_run(rid, "partial", "fedcba9876543210", "{}",
                  started_at=datetime(2026, 12, 13, 13, 0, tzinfo=UTC))
    for method, ev_key in world["methods"].items():
        summary = json.loads((store / "evaluations" / ev_key / "metrics_summary.json").read_text())
        reg.add_evaluation(rid, method, "lt3d", world["detections"][method], ev_key, summary)
    paths = write_report(store, rid[:12])
    assert paths.html == store / "runs" / rid / "report.html"
    p = _parse(paths.html.read_text())
    head = p.sections["method-table"]["text"]
    assert "synth" in head and "not yet (running)" in head and "No stage recorded" in head
    assert p.facts["method-table"]["status"] == "running"
    assert p.tables["methods"][0][-1] == "NDS"  # one preset: no nuScenes columns
    assert p.sections["confusion"]["imgs"] == 0
    assert "No confusion breakdown recorded" in p.sections["confusion"]["text"]
    dist = p.sections["distance-visibility"]
    assert dist["imgs"] == 0
    assert "No distance breakdown recorded" in dist["text"]
    assert "No visibility breakdown recorded" in dist["text"]
    assert p.sections["gallery"]["imgs"] >= 2  # the dataset from the evaluations' summaries


def test_cli_report(world: dict[str, Any], tmp_path: Path) -> None:
    from lt3d.cli import app

    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(app, ["report", "latest", "--store", str(world["store"]),
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(out / "report.html")
    assert (out / "report.html").is_file() and (out / "report.md").is_file()
    bad = runner.invoke(app, ["report", "r1999", "--store", str(world["store"])])
    assert bad.exit_code == 2
    assert "no run matching 'r1999'" in bad.stderr


def _chromium(args: list[str], user_dir: Path) -> subprocess.CompletedProcess[str]:
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={user_dir}", "--window-size=1400,6000"]
    return subprocess.run([str(CHROMIUM), *flags, *args], capture_output=True, text=True,
                          timeout=60, check=False)


def test_renders_in_chromium(world: dict[str, Any], tmp_path: Path) -> None:
    if not CHROMIUM.is_file():
        pytest.skip("install Debian's chromium package (make test does)")
    report = world["paths"].html
    shot = tmp_path / "screenshot.png"
    res = _chromium([f"--screenshot={shot}", report.resolve().as_uri()], tmp_path / "u1")
    assert res.returncode == 0, res.stderr[-2000:]
    assert shot.is_file() and shot.stat().st_size > 20_000
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (6000, 1400)
    assert float(img.std()) > 10.0  # not a single colour
    keep = report.parent / "screenshot.png"
    shutil.copyfile(shot, keep)
    print(f"screenshot: {keep}")

    res = _chromium(["--virtual-time-budget=5000", "--dump-dom", report.resolve().as_uri()],
                    tmp_path / "u2")
    assert res.returncode == 0, res.stderr[-2000:]
    dom = res.stdout
    body = re.search(r"<body[^>]*>", dom)
    assert body is not None
    n_img = report.read_text().count("<img ")
    assert 'data-images-ok="true"' in body.group(0)
    assert f'data-images="{n_img}"' in body.group(0)
    for sid, _ in SECTIONS:
        assert f'<section id="{sid}">' in dom

    # What the browser built: the truths the report must tell (issue 16 item 1).
    p = _parse(dom)
    reg = Registry(world["store"])
    run = reg.run(world["run_id"])
    facts = p.facts["method-table"]
    assert (facts["status"], facts["ended"]) == ("completed", _ended(run))
    assert len(p.banners) == 1 and p.banners[0].startswith(f"{SIMULATED}: ")
    assert p.tables["methods"][1:] == _expected_methods(world["store"], world["run_id"])
    assert [r[5] for r in p.tables["methods"][1:]] == ["n/a"] * len(METHODS)  # Few: no GT
    ranges = load_preset("lt3d").class_range()
    assert [r[0] for r in p.tables["distance"][1:]] == _distance_labels(ranges)
    _check_gallery_layouts(p)

    # The cached re-run's page, in the browser too: its own status and end time.
    page_b = world["pages"][world["run_b"]].html
    res = _chromium(["--virtual-time-budget=5000", "--dump-dom", page_b.resolve().as_uri()],
                    tmp_path / "u3")
    assert res.returncode == 0, res.stderr[-2000:]
    facts_b = _parse(res.stdout).facts["method-table"]
    run_b = reg.run(world["run_b"])
    assert (facts_b["run id"], facts_b["status"], facts_b["ended"]) == (
        world["run_b"], "completed", _ended(run_b))


def _check_gallery_layouts(p: _Sections) -> None:
    """Every gallery figure: labels inside the plot, pairwise disjoint; legend and key outside
    the plot; all within the decoded image (its natural size, set by the page's script)."""
    figures = [f for f in p.figures if f["section"] == "gallery"]
    assert len(figures) >= 2 and all(f["layout"] is not None for f in figures)
    labelled = 0
    for f in figures:
        lay = f["layout"]
        w, h = (int(v) for v in f["img"]["data-natural"].split("x"))
        assert [w, h] == lay["size"], f["id"]
        plot, legend, key = lay["plot"], lay["legend"], lay["key"]
        rects = [tuple(lab[:4]) for lab in lay["labels"]]
        for a, b in combinations(rects, 2):
            assert not overlaps(a, b), (f["id"], a, b)
        for r in rects:
            assert plot[0] <= r[0] < r[2] <= plot[2] and plot[1] <= r[1] < r[3] <= plot[3], r
        assert not overlaps(legend, plot), f["id"]
        assert key is None or not overlaps(key, plot)
        for r in [plot, legend, *([key] if key else []), *rects]:
            assert 0 <= r[0] and 0 <= r[1] and r[2] <= w + 0.5 and r[3] <= h + 0.5, (f["id"], r)
        labelled += len(rects)
    assert labelled >= 2 * len(figures)  # labels were drawn, not dropped


def test_end_of_run_table_piped(world: dict[str, Any]) -> None:
    """The table ``lt3d benchmark`` ends with (``runs show`` prints the same), stdout piped:
    both presets, n/a for the group without GT, SIMULATED marks, no wrapping at 80 columns."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    env["LT3D_LOG_LEVEL"] = "WARNING"
    res = subprocess.run([sys.executable, "-m", "lt3d", "runs", "show", world["run_id"],
                          "--store", str(world["store"])], capture_output=True, text=True,
                         timeout=120, check=False, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.splitlines()
    head = next(line for line in lines if "nuScenes mAP" in line)
    cols = [c.strip() for c in head.strip("┃│ ").split("┃")]
    assert cols == ["method", "detections", "All", "Many", "Medium", "Few", "mAP_H@LCA1",
                    "mAP_H@LCA2", "NDS", "nuScenes mAP", "nuScenes NDS"]
    expected = {r[0]: r for r in _expected_methods(world["store"], world["run_id"])}
    for method in METHODS:
        row = next(line for line in lines if line.startswith(f"│ {method} "))
        cells = [c.strip() for c in row.strip("│ ").split("│")]
        assert cells == expected[method], (cells, expected[method])  # one line: not wrapped
        assert cells[5] == "n/a"
    assert max(len(line) for line in lines) > 80
    assert any(line.startswith("SIMULATED: ") for line in lines)
    assert f"report: {world['pages'][world['run_id']].html}" in res.stdout


def test_runs_compare_title_names_the_baseline_first(world: dict[str, Any]) -> None:
    from lt3d.cli import app

    a, b = world["run_id"], world["run_b"]
    res = CliRunner().invoke(app, ["runs", "compare", a, b, "--store", str(world["store"])])
    assert res.exit_code == 0, res.output
    title = res.stdout.lstrip().splitlines()[0]
    assert title.startswith(f"A {a} -> B {b} (A is the baseline; delta = B - A): 0 regressions")
    assert f"{b} vs {a}" not in res.stdout
    head = next(line for line in res.stdout.splitlines() if "delta" in line and "┃" in line)
    cols = [c.strip() for c in head.strip("┃ ").split("┃")]
    assert cols[5:8] == ["A", "B", "delta"]


@pytest.mark.parametrize(("fusion", "expected"), [
    ({"methods": ["lidar-only", "mmf", "mmlf"], "calibrate": ["mmlf"]}, "mmlf"),
    ({"methods": ["lidar-only", "mmlf", "mmf"], "calibrate": []}, "mmf"),
])
def test_fused_method_comes_from_the_config(world: dict[str, Any], tmp_path: Path,
                                            fusion: dict[str, Any], expected: str) -> None:
    from lt3d.reports.html import _load_run

    store = tmp_path / "store"
    shutil.copytree(world["store"], store)
    reg = Registry(store)
    rid = "r20261213T140000-f00d00"
    reg.start_run(rid, "fusion-order", "0123456789abcdef", json.dumps({"fusion": fusion}),
                  started_at=datetime(2026, 12, 13, 14, 0, tzinfo=UTC))
    for method, ev_key in world["methods"].items():
        summary = json.loads((store / "evaluations" / ev_key / "metrics_summary.json").read_text())
        reg.add_evaluation(rid, method, "lt3d", world["detections"][method], ev_key, summary)
    r = _load_run(Store(store), rid)
    fused, lidar = r.fused_method(), r.lidar_method()
    assert fused is not None and fused.method == expected
    assert lidar is not None and lidar.method == "lidar-only"


def test_a_page_that_cannot_be_written_fails_the_run(world: dict[str, Any], tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from lt3d.pipeline.benchmark import run_benchmark
    from lt3d.reports import html as report_html

    store = tmp_path / "store"
    shutil.copytree(world["store"], store)

    def broken(*args: Any, **kw: Any) -> Any:
        raise OSError(28, "No space left on device", "runs/x/report.html")

    monkeypatch.setattr(report_html, "write_run_report", broken)
    with pytest.raises(OSError):
        run_benchmark(world["config"], store)
    run = Registry(store).run("latest")
    assert run["status"] == "failed" and "No space left on device" in run["error"]
    assert not (store / "runs" / run["run_id"]).exists()
