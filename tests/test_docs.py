"""The API site (`make docs`): a strict mkdocs build from the docstrings, the generated
pages, equation numbers in the search index, and a broken reference failing the build."""

import importlib.util
import json
import logging
import re
from html import unescape
from pathlib import Path

import nbformat
import pytest
from mkdocs.commands.build import build
from mkdocs.config import load_config
from mkdocs.exceptions import Abort
from mkdocs.plugins import BasePlugin
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    """A site-source module of docs/ (not a package) by its file."""
    spec = importlib.util.spec_from_file_location(f"jilmpc_docs_{name}", ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


hooks = _load("_hooks")
griffe_ext = _load("_griffe_doctests")


def _config(site_dir: Path):
    return load_config(config_file=str(ROOT / "mkdocs.yml"), site_dir=str(site_dir))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The site as `make docs` builds it (strict: any warning aborts), into a tmp folder."""
    out = tmp_path_factory.mktemp("site")
    build(_config(out))
    return out


def test_strict_build_has_every_page(site):
    pages = {p.relative_to(site).as_posix() for p in site.rglob("*.html")}
    expected = {f"api/{page}.html" for page, _, _ in hooks.API_PAGES}
    expected |= {"index.html", "tour.html"} | {f"notebooks/{n}.html" for n in hooks.NOTEBOOKS}
    assert expected <= pages, expected - pages
    # the docstrings were rendered, not only the page titles: a signature and an example,
    # the example as highlighted Python (the ">>>" prompt), not as Markdown quotes
    lifted = (site / "api" / "lifted.html").read_text()
    assert 'id="jilmpc.lifted.block_toeplitz"' in lifted
    assert '<span class="gp">&gt;&gt;&gt; </span><span class="n">block_toeplitz</span>' in lifted
    for page, _, _ in hooks.API_PAGES:
        html = (site / "api" / f"{page}.html").read_text()
        assert "<blockquote>" not in html, page            # a doctest read as Markdown
        assert not re.search(r":(func|class|meth|mod|attr):", _text(html)), page  # Sphinx roles


def test_every_public_module_has_a_page():
    """Each module of the package (and the experiment registry) is on exactly one page, so
    a new top-level module must be given a group in docs/_hooks.py."""
    shown = [name for _, _, names in hooks.API_PAGES for name, _ in hooks.page_modules(names)]
    assert len(shown) == len(set(shown))
    found = set()
    for p in (ROOT / "jilmpc").rglob("*.py"):
        parts = p.relative_to(ROOT).with_suffix("").parts
        if any(part.startswith("_") for part in parts[:-1]) or (
                parts[-1].startswith("_") and parts[-1] != "__init__"):
            continue
        found.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    found.discard("jilmpc")   # the top-level re-exports: every name is on its module's page
    assert found <= set(shown), found - set(shown)
    with pytest.raises(ValueError, match="neither a module nor a package"):
        hooks.page_modules(["jilmpc.no_such_module"])


def test_equation_numbers_are_search_terms(site):
    """The search index holds each docstring, and its separator keeps "2.55" one token:
    Φ of (2.55) is found under ilmpc_batch_map, the ILO's (4.31) under ILO."""
    index = json.loads((site / "search" / "search_index.json").read_text())
    sep = re.compile(index["config"]["separator"])
    by_loc = {d["location"]: d for d in index["docs"]}

    def terms(loc):
        d = by_loc[loc]
        return set(sep.split(d["title"] + " " + d["text"]))

    assert "2.55" in terms("api/analysis.html#jilmpc.analysis.ilmpc.ilmpc_batch_map")
    assert "4.31" in terms("api/estimation.html#jilmpc.estimation.ilo.ILO")
    assert "1.12" in terms("api/lifted.html#jilmpc.lifted.block_toeplitz")
    assert "2.55" not in set(sep.split("Phi of 2.5 5"))   # the test's own split can miss


def _text(html: str) -> str:
    """The page's article (not the navigation) as plain text."""
    html = html[html.index("<article"):html.index("</article>")]
    return unescape(re.sub(r"<[^>]+>", "", html))


def test_tour_and_notebooks_are_rendered(site):
    """The tour page is the README's section; each notebook page holds every code cell."""
    tour = _text((site / "tour.html").read_text())
    assert "jl.simulate(plant, ctrl, n_batches=20, key=jax.random.key(0))" in tour
    assert "Weights: one QP for Chapters 2–4" in tour and "make demo" not in tour
    assert hooks.readme_section("API tour").startswith("## API tour")
    with pytest.raises(ValueError, match="no '## Nope' section"):
        hooks.readme_section("Nope")
    assert hooks.readme_section("B", "## A\nx\n```\n## not a heading\n```\n## B\ny\n## C\n") \
        == "## B\ny\n"
    nb = nbformat.read(ROOT / "examples" / "quickstart.ipynb", as_version=4)
    page = _text((site / "notebooks" / "quickstart.html").read_text())
    code = [c.source for c in nb.cells if c.cell_type == "code"]
    assert code and all(line.strip() in page for src in code for line in src.splitlines()[:2])


def test_doctest_fencing_and_roles():
    """The griffe extension's text rewriting, on a docstring written for it."""
    doc = ("Sum of :func:`~jilmpc.lifted.block_toeplitz` rows.\n\nExample (two rows):\n"
           "    >>> [1] + [2]\n    [1, 2]\n\n    Text after.\nTail with >>> inside.")
    out = griffe_ext.strip_roles(griffe_ext.fence_doctests(doc))
    assert out == ("Sum of `block_toeplitz` rows.\n\nExample:\n    two rows:\n\n"
                   "    ```pycon\n    >>> [1] + [2]\n    [1, 2]\n    ```\n\n    Text after.\n"
                   "Tail with >>> inside.")
    assert griffe_ext.fence_doctests("Example:\n    >>> 1\n    1") == \
        "Example:\n    ```pycon\n    >>> 1\n    1\n    ```"     # no blank line after a header
    assert griffe_ext.strip_roles(":class:`a.B` and :meth:`C.d`") == "`a.B` and `C.d`"


class _BrokenPage(BasePlugin):
    """Adds one page whose mkdocstrings reference names nothing."""

    def on_files(self, files, config):
        files.append(File.generated(config, "broken.md",
                                    content="# Broken\n\n::: jilmpc.lifted.no_such_function\n"))
        return files


def test_a_broken_reference_fails_the_build(tmp_path, caplog):
    config = _config(tmp_path / "site")
    config.plugins["f-test-broken"] = _BrokenPage()
    config.nav.append({"Broken": "broken.md"})
    with caplog.at_level(logging.WARNING), pytest.raises(Abort):
        build(config)
    assert "no_such_function" in caplog.text
