"""Floats in Python's `repr` text, from orjson's, in compiled code.

orjson writes a float with the shortest round-trip digits (Ryu's), which are `repr`'s digits,
in its own layout: an exponent when the decimal point would fall 5 or more places before the
first digit or more than 16 after it ("1e-7", "1.5e17"), else a plain decimal ("0.00001").
`repr` writes an exponent from 4 places before the first digit on and spells it with a sign and
at least two digits ("1e-07", "1.5e+17", "1e-05"). `csv_layout` turns orjson's text of a 2-D
float array into CSV lines of `repr` texts in one pass over its bytes.
"""

import types

import numpy as np

from lkfmu._jit import kernel


def csv_layout(text: bytes, integers: np.ndarray) -> str:
    """orjson's text of a 2-D float array ([[a,b],[c,d]]) as CSV lines ("a,b\\r\\nc,d\\r\\n"),
    each value as `repr` writes it, those of the columns marked in `integers` as `str(int(x))`;
    nan and inf stay orjson's `null`."""
    source = np.frombuffer(text, dtype=np.uint8)
    out = np.empty(len(source) + len(source) // 2 + 8, dtype=np.uint8)
    return out[:_layout(source, integers, out)].tobytes().decode()


_E, _DOT, _MINUS, _ZERO, _COMMA, _CLOSE = (ord(c) for c in "e.-0,]")
_CR, _LF, _PLUS, _FIVE = ord("\r"), ord("\n"), ord("+"), ord("5")


@kernel
def _layout(source, integers, out):
    """The pass of `csv_layout` into `out`; returns the length written."""
    i, n, k, column = 2, len(source) - 2, 0, 0  # inside the outer [[ ]]
    while i < n:
        start, e = i, 0
        c = source[i]
        while c != _COMMA and c != _CLOSE:  # a plain value is copied as it is scanned
            out[k] = c
            if c == _E:
                e = i
            k, i = k + 1, i + 1
            c = source[i]
        first = start + 1 if source[start] == _MINUS else start
        if integers[column] or e or (i - first > 6 and source[first + 5] == _ZERO and source[first + 1] == _DOT):
            k = _value(source, start, i, integers[column], out, k - (i - start))
        if c == _COMMA:
            out[k] = _COMMA
            k, i, column = k + 1, i + 1, column + 1
        else:  # "],[" between rows, "]]" at the end
            out[k], out[k + 1] = _CR, _LF
            k, i, column = k + 2, i + 3, 0
    return k


@kernel
def _value(source, start, end, integer, out, k):
    """One of orjson's values, source[start:end], written at out[k:] as repr (or str(int(x)))
    writes it; returns the new end of `out`."""
    first = start + 1 if source[start] == _MINUS else start
    if integer:  # "12.0" -> "12", "-0.0" -> "0"
        dot = first
        while dot < end and source[dot] != _DOT:
            dot += 1
        return _copy(source, start if dot > first + 1 or source[first] != _ZERO else first, dot, out, k)
    e = first
    while e < end and source[e] != _E:
        e += 1
    if e < end:  # "d[.ddd]e[-]x": repr's sign and two digits at least
        k = _copy(source, start, e + 1, out, k)
        negative = source[e + 1] == _MINUS
        digits = e + 2 if negative else e + 1
        out[k] = _MINUS if negative else _PLUS
        if end - digits == 1:
            out[k + 1] = _ZERO
            k += 1
        return _copy(source, digits, end, out, k + 1)
    if end - first > 6 and source[first + 1] == _DOT and source[first + 2] == _ZERO and source[first + 3] == _ZERO \
            and source[first + 4] == _ZERO and source[first + 5] == _ZERO and source[first] == _ZERO:
        # "0.0000ddd" (1e-5 <= |x| < 1e-4): "d.dde-05"
        k = _copy(source, start, first + 1, out, k) - 1  # the sign, if any, then the first digit over the 0
        out[k] = source[first + 6]
        k += 1
        if end - first > 7:
            out[k] = _DOT
            k = _copy(source, first + 7, end, out, k + 1)
        out[k], out[k + 1], out[k + 2], out[k + 3] = _E, _MINUS, _ZERO, _FIVE
        return k + 4
    return _copy(source, start, end, out, k)


@kernel
def _copy(source, start, end, out, k):
    """source[start:end] to out[k:]; returns the new end of `out`."""
    for j in range(start, end):
        out[k] = source[j]
        k += 1
    return k


COMPILED = not isinstance(_layout, types.FunctionType)  # as plain Python the pass is slower than repr itself
