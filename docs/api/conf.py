"""Sphinx configuration of the API reference (``make docs``; ``tests/test_api_docs.py``
builds it with warnings as errors).

The reference pages are generated at build time from each package's ``__all__``
(:func:`write_reference`), so a new public name gets its page without editing an .rst.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

project = "rimeo_ppl"
author = "rimeo_ppl contributors"
copyright = "rimeo_ppl contributors"
release = importlib.import_module("rimeo_ppl").__version__

extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax",
              "myst_parser"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build"]
html_theme = "alabaster"
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
# A class's page shows its inherited members too (a learner: the session API of
# IncrementalLearner), not those of the builtin bases (exceptions, tuples, floats).
INHERITED = "BaseException, Exception, Warning, tuple, float, dict, object"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
# The learners document their keyword options as "Options:" (and "Extra options:").
napoleon_custom_sections = [("Options", "params_style"), ("Extra options", "params_style")]
myst_heading_anchors = 3
# The narrative pages are the repository's own markdown files, included as they are:
# their links point into the repository (source files, notebooks, ../shared), which are
# not pages of this site.
suppress_warnings = ["myst.xref_missing"]

#: The packages of the reference, in page order.
PACKAGES = ["rimeo_ppl", "rimeo_ppl.models", "rimeo_ppl.inference", "rimeo_ppl.learners",
            "rimeo_ppl.interop", "rimeo_ppl.experiments"]


def reference_pages() -> dict[str, str]:
    """``{page name: rst text}``: a page per package (every name of its ``__all__``) and
    a page per module that a package exports (``rimeo_ppl.metrics``).  A name exported by
    more than one package is described once, on the page of the package it comes from
    (or the first listing it), and cross-referenced from the others."""
    home: dict[int, str] = {}
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        for name in mod.__all__:
            obj = getattr(mod, name)
            owner = getattr(obj, "__module__", "") or ""
            best = max((p for p in PACKAGES if owner == p or owner.startswith(p + ".")),
                       key=len, default=pkg)
            home.setdefault(id(obj), best if name in importlib.import_module(best).__all__
                            and getattr(importlib.import_module(best), name) is obj
                            else pkg)
    pages: dict[str, str] = {}
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        lines = [pkg, "=" * len(pkg), "", f".. automodule:: {pkg}", "   :no-members:", ""]
        for name in mod.__all__:
            obj = getattr(mod, name)
            if inspect.ismodule(obj):
                pages[obj.__name__] = "\n".join([
                    obj.__name__, "=" * len(obj.__name__), "",
                    f".. automodule:: {obj.__name__}", "   :members:", ""])
                lines += [f"* :doc:`{obj.__name__}` (module)", ""]
                continue
            if home.get(id(obj), pkg) != pkg:
                where = home[id(obj)]
                role = "class" if inspect.isclass(obj) else "func" if callable(obj) \
                    else "data"
                lines += [f"* ``{pkg}.{name}``: :py:{role}:`{where}.{name}`", ""]
                continue
            if inspect.isclass(obj):
                directive = "autoexception" if issubclass(obj, BaseException) \
                    else "autoclass"
                lines += [f".. {directive}:: {pkg}.{name}",
                          f"   :inherited-members: {INHERITED}", ""]
            elif callable(obj):
                lines += [f".. autofunction:: {pkg}.{name}", ""]
            else:
                lines += [f".. autodata:: {pkg}.{name}", "   :no-value:", ""]
        pages[pkg] = "\n".join(lines)
    return pages


def write_reference(app=None) -> None:
    out = HERE / "reference"
    out.mkdir(exist_ok=True)
    pages = reference_pages()
    for name, text in pages.items():
        path = out / f"{name}.rst"
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
    for path in out.glob("*.rst"):
        if path.stem not in pages:
            path.unlink()


def learner_signature(app, what, name, obj, options, signature, return_annotation):
    """The learners check their MDP in ``__new__(cls, *args, **kwargs)``: show the
    signature of their ``__init__`` instead."""
    from rimeo_ppl.learners import IncrementalLearner

    if what == "class" and inspect.isclass(obj) and issubclass(obj, IncrementalLearner):
        sig = inspect.signature(obj.__init__)
        params = list(sig.parameters.values())[1:]  # without self
        text = str(sig.replace(parameters=params, return_annotation=sig.empty))
        return text.replace("'", ""), None
    return None


def setup(app):
    app.connect("builder-inited", write_reference)
    app.connect("autodoc-process-signature", learner_signature)
