"""Sphinx configuration: autodoc + napoleon (Google style), doctest, sphinx-gallery tutorials, MyST, furo."""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import lexalm  # noqa: E402

project = "lexalm"
author = "lexalm developers"
release = version = lexalm.__version__
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.doctest",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinx_gallery.gen_gallery",
    "myst_parser",  # docs/design.md, included by design.rst
]
napoleon_google_docstring = True
napoleon_numpy_docstring = False
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
html_theme = "furo"
html_title = f"lexalm {release}"
exclude_patterns = ["_build"]
sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "docs" / "tutorials"),
    "gallery_dirs": "tutorials",
    "filename_pattern": r"/plot_",
    "abort_on_example_error": True,
    "download_all_examples": False,
    "within_subsection_order": "FileNameSortKey",
    "reset_modules": ("matplotlib",),
    "show_memory": False,
}
doctest_global_setup = "import torch\nimport lexalm"
nitpicky = False
