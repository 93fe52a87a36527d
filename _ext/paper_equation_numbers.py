"""Show the paper's equation numbers: a label ``eq-N`` is displayed, and cited by {eq}, as (N).

Sphinx numbers equations by a running count per page; the book labels each equation with the
number it has in the paper, so the page and the paper agree.
"""
import re

from sphinx.domains.math import MathDomain

_PAPER_LABEL = re.compile(r"eq-(\d+)")
_note_equation = MathDomain.note_equation


def _note_paper_equation(self, docname, labelid, location=None):
    _note_equation(self, docname, labelid, location)
    match = _PAPER_LABEL.fullmatch(labelid)
    if match:
        self.equations[labelid] = (docname, int(match.group(1)))


def setup(app):
    MathDomain.note_equation = _note_paper_equation
    return {"parallel_read_safe": True, "parallel_write_safe": True}
