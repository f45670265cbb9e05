"""Sphinx configuration: the pages in Markdown (MyST), the API from numpydoc docstrings.

Built strictly in CI: ``sphinx-build -W --keep-going -b html docs docs/_build/html``.
"""

project = "hil"
author = "the hil developers"
extensions = ["myst_parser", "sphinx.ext.autodoc", "numpydoc"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build"]
myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3
html_theme = "alabaster"
# The attributes are listed by numpydoc from the docstrings; autodoc lists no members twice.
numpydoc_show_class_members = False
autodoc_member_order = "bysource"
autodoc_typehints = "none"
nitpicky = False
