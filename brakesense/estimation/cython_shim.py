"""What the estimation core's Cython declarations are when it runs as Python without Cython installed: nothing.

The core's modules are compiled by Cython at install (``setup.py``) from their .py sources; their type
declarations (``cython.declare``, ``@cython.locals``, ``@cython.cclass``...) are Cython's "pure Python mode".
Run as Python, they come from Cython's own shadow module when Cython is installed, else from here: decorators
that return what they decorate, declarations that declare nothing.
"""

from __future__ import annotations

compiled = False

double = float
bint = bool
Py_ssize_t = int
long = int


def _same(f):
    return f


cclass = ccall = cfunc = inline = final = _same


def locals(**_types):  # noqa: A001 - Cython's name
    return _same


def returns(_type):
    return _same


def declare(_type=None, value=None, **_kw):
    return value
