"""``lt3d report``: the self-contained HTML report and its Markdown twin (issue 7 item 4)."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from datetime import UTC, datetime
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import cv2
import pytest
from typer.testing import CliRunner

from lt3d.pipeline.registry import Registry
from lt3d.reports.html import NO_ABLATION, SECTIONS, write_report

sys.path.insert(0, str(Path(__file__).parent))
from report_world import build_report_store

CHROMIUM = Path("/usr/bin/chromium")
IMG_RE = re.compile(r'<img src="data:image/png;base64,[A-Za-z0-9+/=]+"')


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("report_world")
    w = build_report_store(tmp)
    w["paths"] = write_report(w["store"], w["run_id"])
    return w


class _Sections(HTMLParser):
    """Section id -> (h2 text, number of <img>, text content); table id -> rows of cells."""

    def __init__(self) -> None:
        super().__init__()
        self.sections: dict[str, dict[str, Any]] = {}
        self.tables: dict[str, list[list[str]]] = {}
        self._sec: str | None = None
        self._tag: list[str] = []
        self._table: str | None = None
        self._row: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self._tag.append(tag)
        if tag == "section":
            self._sec = str(a["id"])
            self.sections[self._sec] = {"h2": "", "imgs": 0, "text": ""}
        elif tag == "img" and self._sec:
            self.sections[self._sec]["imgs"] += 1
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
        if tag == "section":
            self._sec = None
        elif tag == "table":
            self._table = None
        elif tag == "tr" and self._row is not None and self._table:
            self.tables[self._table].append(self._row)
            self._row = None

    def handle_data(self, data: str) -> None:
        if self._sec is None:
            return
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


def test_method_table_matches_registry(world: dict[str, Any]) -> None:
    p = _parse(world["paths"].html.read_text())
    head, *rows = p.tables["methods"]
    assert head == ["method", "All", "Many", "Medium", "Few", "mAP_H LCA1", "mAP_H LCA2", "NDS"]
    metrics = Registry(world["store"]).metrics(world["run_id"]).to_pylist()

    def value(method: str, metric: str, group: str | None, lca: int | None) -> str:
        got = [m["value"] for m in metrics if m["method"] == method and m["metric"] == metric
               and m["group_name"] == group and m["lca"] == lca and m["preset"] == "lt3d"]
        assert len(got) == 1
        return _pct(got[0])

    expected = [
        [m, *(value(m, "group_map", g, 0) for g in ("All", "Many", "Medium", "Few")),
         value(m, "group_map", "All", 1), value(m, "group_map", "All", 2),
         value(m, "nds", None, None)]
        for m in sorted(world["methods"])
    ]
    assert rows == expected
    # The header names the run and its recorded facts.
    header = p.sections["method-table"]["text"]
    run = Registry(world["store"]).run(world["run_id"])
    for fact in (run["run_id"], run["config_hash"], run["code_version"], "synth", "mini_val",
                 *json.loads(run["detector_keys"]).values()):
        assert fact in header
    assert len(p.tables["stages"]) == 1 + len(run["stages"])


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
    b = write_report(world["store"], world["run_id"][:9], tmp_path / "b")
    fa, fb = _files(a.html.parent), _files(b.html.parent)
    assert fa == fb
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
    assert grid[1][3:] == ["25.0", "50.0", "12.5", "6.2"]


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
    assert paths.html == store / "reports" / rid / "report.html"
    p = _parse(paths.html.read_text())
    head = p.sections["method-table"]["text"]
    assert "synth" in head and "not yet (running)" in head and "No stage recorded" in head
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
