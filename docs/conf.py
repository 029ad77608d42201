"""Sphinx configuration for sklearn-qbsp.

The package is installed (editable) before the docs are built, so autodoc imports it
from the environment; no ``sys.path`` manipulation is needed.
"""

from importlib.metadata import PackageNotFoundError, version

project = "sklearn-qbsp"
author = "sklearn-qbsp developers"
copyright = "sklearn-qbsp developers"

try:
    release = version("sklearn-qbsp")
except PackageNotFoundError:
    release = "0.1.0"
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
]

templates_path = ["_templates"]

autosummary_generate = True
# Classes document only the methods they define (see _templates/autosummary/class.rst):
# docstrings inherited from scikit-learn's mixins carry :ref: roles into scikit-learn's
# own docs, which cannot resolve here and would fail the -W build.
numpydoc_show_class_members = False

exclude_patterns = ["_build"]

# The gallery: every ``examples/plot_*.py`` script is run during the build and rendered with
# its printed output and figures into ``auto_examples/`` (generated, git-ignored), with
# links from the code to the API pages of ``sklearn_qbsp``.
sphinx_gallery_conf = {
    "examples_dirs": "../examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "doc_module": ("sklearn_qbsp",),
    # The scripts are named in reading order (simple problems first, distillation last).
    "within_subsection_order": "FileNameSortKey",
    # Run every example on every build, even when its source is unchanged since the last
    # one: an example whose output is kept from an earlier build would hide a change of the
    # package that breaks it or changes its pictures.
    "run_stale_examples": True,
    # One zip of every script and notebook is of little use for a handful of examples; each
    # page still offers its own script and notebook.
    "download_all_examples": False,
    "remove_config_comments": True,
}

html_theme = "pydata_sphinx_theme"
html_title = "sklearn-qbsp"


def _skip_metadata_request_methods(app, what, name, obj, skip, options):
    """Hide the ``set_*_request`` methods scikit-learn generates for metadata routing.

    Their docstrings reference scikit-learn's glossary and user guide, which this build
    cannot resolve.
    """
    if name.startswith("set_") and name.endswith("_request"):
        return True
    return None


def setup(app):
    app.connect("autodoc-skip-member", _skip_metadata_request_methods)
