"""mkdocs hooks of the API site (mkdocs.yml ``hooks:``): pages made at build time.

* ``api/PAGE.md``: one page per module group (:data:`API_PAGES`); a package's page shows
  its docstring, then every public submodule in turn (found on disk, so a new module
  appears without editing anything here).
* ``tour.md``: the README's "API tour" section (up to the next level-2 heading), so the
  site shows the same text as the README.
* ``notebooks/NAME.md``: each examples/NAME.ipynb converted with nbformat: Markdown cells
  as they are, code cells as Python blocks, stored outputs (text, PNG) below them.
"""

from __future__ import annotations

import base64
from pathlib import Path

import nbformat
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ("quickstart", "own_plant")
# (page, title, modules or packages), in the order data flows through the library
API_PAGES = (
    ("systems", "Systems", ("jilmpc.systems",)),
    ("lifted", "Lifted matrices", ("jilmpc.lifted",)),
    ("estimation", "Estimation", ("jilmpc.estimation",)),
    ("identification", "Identification", ("jilmpc.identification",)),
    ("qp", "QP solver", ("jilmpc.qp",)),
    ("controllers", "Controllers", ("jilmpc.controllers",)),
    ("plants", "Plants", ("jilmpc.plants",)),
    ("simulate", "Closed loop, sweeps, tuning",
     ("jilmpc.simulate", "jilmpc.sweep", "jilmpc.tune", "jilmpc.status")),
    ("analysis", "Analysis", ("jilmpc.analysis",)),
    ("plotting", "Plotting", ("jilmpc.plotting",)),
    ("cli", "Command line and experiments", ("jilmpc.cli", "jilmpc_experiments.registry")),
)
_SOURCE = {"jilmpc": ROOT / "jilmpc", "jilmpc_experiments": ROOT / "experiments"}


def _path(dotted: str) -> Path:
    top, *rest = dotted.split(".")
    return _SOURCE[top].joinpath(*rest)


def page_modules(names) -> list[tuple[str, bool]]:
    """(dotted name, is_package) of everything a page shows: each package, then its public
    submodules (sorted), and each plain module."""
    out = []
    for name in names:
        folder = _path(name)
        if (folder / "__init__.py").is_file():
            out.append((name, True))
            out += [(f"{name}.{p.stem}", False) for p in sorted(folder.glob("*.py"))
                    if not p.stem.startswith("_")]
        elif folder.with_suffix(".py").is_file():
            out.append((name, False))
        else:
            raise ValueError(f"API page lists {name!r}, which is neither a module nor a package")
    return out


def api_page(title: str, names) -> str:
    """The Markdown of one API page: mkdocstrings ``:::`` blocks (a package: its
    docstring only, its submodules follow)."""
    parts = [f"# {title}"]
    for name, package in page_modules(names):
        parts.append(f"::: {name}" + ("\n    options:\n      members: false" if package else ""))
    return "\n\n".join(parts) + "\n"


def readme_section(title: str, text: str | None = None) -> str:
    """The README's ``## title`` section, its heading and subsections included."""
    text = (ROOT / "README.md").read_text() if text is None else text
    lines, out, inside, fence = text.splitlines(), [], False, False
    for line in lines:
        if line.startswith("```"):
            fence = not fence
        if not fence and line.startswith("## "):
            if inside:
                break
            inside = line[3:].strip() == title
        if inside:
            out.append(line)
    if not out:
        raise ValueError(f"README.md has no '## {title}' section")
    return "\n".join(out) + "\n"


def notebook_markdown(path: Path) -> str:
    """A notebook as one Markdown page (cells in order, stored outputs included)."""
    nb = nbformat.read(path, as_version=4)
    parts = [f"*This page is `examples/{path.name}`; run the notebook itself to execute it.*\n"]
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            parts.append(cell.source)
        elif cell.cell_type == "code":
            parts.append(f"```python\n{cell.source}\n```")
            for out in cell.get("outputs", []):
                parts.append(_output(out))
    return "\n\n".join(p for p in parts if p) + "\n"


def _output(out) -> str:
    if out.output_type == "stream":
        return f"```text\n{out.text.rstrip()}\n```"
    if out.output_type in ("execute_result", "display_data"):
        data = out.get("data", {})
        if "image/png" in data:
            png = data["image/png"]
            png = png if isinstance(png, str) else base64.b64encode(png).decode("ascii")
            return f'<img alt="output" src="data:image/png;base64,{png.strip()}"/>'
        if "text/plain" in data:
            return f"```text\n{data['text/plain'].rstrip()}\n```"
    if out.output_type == "error":
        return f"```text\n{out.ename}: {out.evalue}\n```"
    return ""


def on_files(files, config):
    """Add the generated pages."""
    for page, title, names in API_PAGES:
        files.append(File.generated(config, f"api/{page}.md", content=api_page(title, names)))
    files.append(File.generated(config, "tour.md", content=readme_section("API tour")))
    for name in NOTEBOOKS:
        files.append(File.generated(config, f"notebooks/{name}.md",
                                    content=notebook_markdown(ROOT / "examples" / f"{name}.ipynb")))
    return files
