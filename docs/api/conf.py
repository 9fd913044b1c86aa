"""Sphinx settings for the API reference (``make docs``): built offline from the
docstrings (Google style with Sphinx roles), with Sphinx's own extensions only."""

import sys
from pathlib import Path

# the package from this checkout, installed or not
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from deepi2p import __version__  # noqa: E402

project = "deepi2p"
release = version = __version__
copyright = "deepi2p authors, MIT license"

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.viewcode"]

napoleon_google_docstring = True
napoleon_numpy_docstring = False

autodoc_member_order = "bysource"
# an override without a docstring (a Lightning hook, forward) is left out rather than
# shown with Lightning's or torch's text, whose roles point into their own docs
autodoc_inherit_docstrings = False
# signatures keep their annotations; the descriptions carry the shapes
autodoc_typehints = "signature"

exclude_patterns = ["_build"]
html_theme = "alabaster"
