"""The README: its Python examples run as written, its links and docs/'
point at files and headings that exist, and its first screen says what
the project is and shows."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def test_quick_start_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    scripts = [b for b in blocks if not b.lstrip().startswith(">>>")]
    assert scripts, "the README has a quick start"
    for script in scripts:
        namespace = {}
        exec(compile(script, str(README), "exec"), namespace)
        if "backward()" in script:
            # The quick start ends with a backward pass through every op it shows.
            assert namespace["target"].grad is not None and namespace["depth"].grad is not None
    assert any("load_manydepth" in script for script in scripts)


def anchors(path: Path) -> set[str]:
    """GitHub's anchors of a markdown file's headings."""
    found = set()
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            found.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return found


def test_every_relative_link_points_at_a_file_or_heading():
    broken = []
    for path in [README, *DOCS]:
        text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            file, _, anchor = target.partition("#")
            linked = (path.parent / file).resolve() if file else path
            if not linked.exists():
                broken.append(f"{path.name}: {target}")
            elif anchor and linked.suffix == ".md" and anchor not in anchors(linked):
                broken.append(f"{path.name}: {target} (no such heading)")
    assert not broken, broken


def test_the_first_screen_says_what_it_shows():
    lines = README.read_text().splitlines()
    first = lines[: next(i for i, line in enumerate(lines) if line.startswith("## "))]
    assert len(first) <= 40, len(first)
    screen = "\n".join(first)
    assert "https://doi.org/10.1145/3581783.3612042" in screen and "CITATION.cff" in screen
    assert "make demo" in screen and "make test" in screen and "runs/demo/report.md" in screen
    assert "![" in screen and "docs/demo.png" in screen
    for command in ("mfdgeo-train", "mfdgeo-evaluate", "mfdgeo-predict", "mfdgeo-pipeline"):
        assert f"`{command}`" in screen
    assert "mfdgeo.cli.predict --target_image_path" in screen  # a depth map of one's photo
    assert "GPU" in screen
    for doc in ("training", "results", "performance", "deviations", "design"):
        assert f"(docs/{doc}.md)" in screen


def test_license_and_citation():
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    citation = (ROOT / "CITATION.cff").read_text()
    assert "doi: 10.1145/3581783.3612042" in citation and "preferred-citation:" in citation
