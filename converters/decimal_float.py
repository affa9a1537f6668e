"""JSON numbers -> float64 in numba, rounded exactly as Python's ``float`` (and ``json.loads``).

:func:`parse_json_number` reads one JSON number (RFC 8259 grammar) from a byte buffer. A number
is either decided in the kernel, or handed back to Python ("deferred") when the kernel cannot
prove the correctly rounded result; it never returns a value that differs from Python's. The
plain twin is Python's own ``float(text)`` (tests compare the two bit for bit).

How a number is decided (decimal mantissa ``w`` of at most 19 digits, exponent ``q``):

* Clinger's fast path: ``w <= 2**53`` and ``|q| <= 22`` make ``w`` and ``10**|q|`` exact
  doubles, so one IEEE multiply or divide is the correctly rounded result.
* Otherwise the Eisel-Lemire algorithm (as in Go's ``strconv/eisel_lemire.go``, Lemire 2021,
  "Number Parsing at a Gigabyte per Second"): ``w`` times a 128-bit truncation of ``10**q``;
  when the truncation leaves the rounding undecided (about one number in a million, and exact
  halfway cases), the number is deferred.
* Integers below 2**64, and values whose mantissa is a multiple of ``5**-q`` (a binary fraction
  written in full, as float32 values are): an integer conversion rounded once, then exact.
* More than 19 significant digits, or an exponent outside the table: deferred.
"""

from __future__ import annotations

import numba
import numpy as np

POW10_MIN = -348
POW10_MAX = 347

OK_FLOAT = 0  # the value is in ``value``
OK_BITS = 1  # the value's IEEE bits are in ``bits``
DEFERRED = 2  # a valid JSON number the kernel cannot round: Python's float(text) decides
INVALID = -1  # not a JSON number


def _pow10_table() -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) uint64 halves of ``10**q`` normalised to [2**127, 2**128) and rounded down,
    for q in [POW10_MIN, POW10_MAX] (exact integer arithmetic, so nothing is shipped)."""
    hi = np.empty(POW10_MAX - POW10_MIN + 1, dtype=np.uint64)
    lo = np.empty_like(hi)
    mask = (1 << 64) - 1
    for k, q in enumerate(range(POW10_MIN, POW10_MAX + 1)):
        if q >= 0:
            v = 10**q
            bl = v.bit_length()
            t = v >> (bl - 128) if bl > 128 else v << (128 - bl)
        else:
            d = 10**-q
            # 2**(bl-1) < d < 2**bl (d is no power of two), so the quotient lies in (2**127, 2**128)
            t = (1 << (127 + d.bit_length())) // d
        hi[k] = t >> 64
        lo[k] = t & mask
    return hi, lo


POW10_HI, POW10_LO = _pow10_table()
EXACT_POW10 = np.array([10.0**k for k in range(23)])  # 1e0 .. 1e22 are exact doubles

_POW10_INT = np.array([10**k for k in range(20)], dtype=np.uint64)
_POW5_INT = np.array([5**k for k in range(28)], dtype=np.uint64)
_U64_MAX = np.uint64(2**64 - 1)
_U32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)


@numba.njit(cache=True, nogil=True, inline="always")
def _mul_64x64(a: np.uint64, b: np.uint64) -> tuple[np.uint64, np.uint64]:
    """(high, low) 64-bit words of the 128-bit product a * b."""
    a0 = a & _U32
    a1 = a >> _S32
    b0 = b & _U32
    b1 = b >> _S32
    w0 = a0 * b0
    t = a1 * b0 + (w0 >> _S32)
    w1 = (t & _U32) + a0 * b1
    hi = a1 * b1 + (t >> _S32) + (w1 >> _S32)
    return hi, a * b


@numba.njit(cache=True, nogil=True, inline="always")
def eisel_lemire(w: np.uint64, q: int, pow_hi: np.ndarray, pow_lo: np.ndarray) -> tuple[bool, np.uint64]:
    """(decided, IEEE bits of +w * 10**q) for w > 0; decided False leaves it to Python."""
    if q < POW10_MIN or q > POW10_MAX:
        return False, np.uint64(0)
    # normalise: shift w left until its top bit is set
    clz = 0
    man = w
    for s in (32, 16, 8, 4, 2, 1):
        if man >> np.uint64(64 - s) == np.uint64(0):
            man = man << np.uint64(s)
            clz += s
    exp2 = ((217706 * q) >> 16) + 64 + 1023 - clz  # floor(q * log2(10)) + ...
    k = q - POW10_MIN
    x_hi, x_lo = _mul_64x64(man, pow_hi[k])
    if (x_hi & np.uint64(0x1FF)) == np.uint64(0x1FF) and x_lo + man < man:
        y_hi, y_lo = _mul_64x64(man, pow_lo[k])
        m_hi = x_hi
        m_lo = x_lo + y_hi
        if m_lo < x_lo:
            m_hi += np.uint64(1)
        if (m_hi & np.uint64(0x1FF)) == np.uint64(0x1FF) and m_lo + np.uint64(1) == np.uint64(0) and y_lo + man < man:
            return False, np.uint64(0)
        x_hi = m_hi
        x_lo = m_lo
    msb = x_hi >> np.uint64(63)
    mant = x_hi >> (msb + np.uint64(9))
    exp2 -= 1 - int(msb)
    if x_lo == np.uint64(0) and (x_hi & np.uint64(0x1FF)) == np.uint64(0) and (mant & np.uint64(3)) == np.uint64(1):
        return False, np.uint64(0)  # possibly exactly halfway: round-half-even needs the exact value
    mant += mant & np.uint64(1)
    mant = mant >> np.uint64(1)
    if mant >> np.uint64(53) > np.uint64(0):
        mant = mant >> np.uint64(1)
        exp2 += 1
    if exp2 <= 0 or exp2 >= 0x7FF:  # subnormal or overflow: Python decides (and refuses inf)
        return False, np.uint64(0)
    return True, (np.uint64(exp2) << np.uint64(52)) | (mant & np.uint64(0x000FFFFFFFFFFFFF))


@numba.njit(cache=True, nogil=True, inline="always")
def parse_json_number(buf: np.ndarray, i: int, n: int, pow_hi: np.ndarray, pow_lo: np.ndarray,
                      exact: np.ndarray) -> tuple[int, int, float, np.uint64]:
    """Read the JSON number starting at ``buf[i]`` (``buf``: (n,) uint8).

    Returns (status, end, value, bits): status OK_FLOAT (``value``), OK_BITS (``bits``, the
    float64's IEEE bits), DEFERRED (valid, let Python's float(buf[i:end]) round it) or INVALID;
    ``end`` is one past the number's last byte.
    """
    j = i
    neg = False
    if j < n and buf[j] == 45:  # '-'
        neg = True
        j += 1
    if j >= n:
        return INVALID, j, 0.0, np.uint64(0)
    w = np.uint64(0)
    digits = 0  # significant digits taken into w (leading zeros are not significant)
    dropped = False  # a non-zero significant digit beyond the 19th
    exp10 = 0
    c = buf[j]
    if c == 48:  # '0': no more integer digits may follow
        j += 1
    elif 49 <= c <= 57:
        while j < n and 48 <= buf[j] <= 57:
            if digits < 19:
                w = w * np.uint64(10) + np.uint64(buf[j] - 48)
                digits += 1
            else:
                exp10 += 1
                if buf[j] != 48:
                    dropped = True
            j += 1
    else:
        return INVALID, j, 0.0, np.uint64(0)
    if j < n and buf[j] == 46:  # '.'
        j += 1
        start = j
        while j < n and 48 <= buf[j] <= 57:
            if digits < 19:
                if digits > 0 or buf[j] != 48:
                    w = w * np.uint64(10) + np.uint64(buf[j] - 48)
                    digits += 1
                exp10 -= 1
            elif buf[j] != 48:
                dropped = True
            j += 1
        if j == start:
            return INVALID, j, 0.0, np.uint64(0)
    if j < n and (buf[j] == 101 or buf[j] == 69):  # 'e' / 'E'
        j += 1
        eneg = False
        if j < n and (buf[j] == 43 or buf[j] == 45):
            eneg = buf[j] == 45
            j += 1
        start = j
        e = 0
        while j < n and 48 <= buf[j] <= 57:
            if e < 100000:
                e = e * 10 + int(buf[j] - 48)
            j += 1
        if j == start:
            return INVALID, j, 0.0, np.uint64(0)
        exp10 += -e if eneg else e
    if j < n and (buf[j] == 46 or buf[j] == 101 or buf[j] == 69 or 48 <= buf[j] <= 57):
        return INVALID, j, 0.0, np.uint64(0)  # e.g. "01", "1.2.3"
    if dropped:
        return DEFERRED, j, 0.0, np.uint64(0)
    if w == np.uint64(0):
        return OK_FLOAT, j, -0.0 if neg else 0.0, np.uint64(0)
    if w <= np.uint64(1 << 53) and -22 <= exp10 <= 22:
        v = float(w)
        v = v * exact[exp10] if exp10 >= 0 else v / exact[-exp10]
        return OK_FLOAT, j, -v if neg else v, np.uint64(0)
    if 0 <= exp10 <= 19 and w <= _U64_MAX // _POW10_INT[exp10]:
        # an integer below 2**64: the integer-to-double conversion rounds half to even, exactly
        v = float(w * _POW10_INT[exp10])
        return OK_FLOAT, j, -v if neg else v, np.uint64(0)
    if -27 <= exp10 < 0 and w % _POW5_INT[-exp10] == np.uint64(0):
        # w * 10**q = (w / 5**-q) * 2**q: an integer rounded once, then an exact power-of-two
        # scaling (float32 values written in full, e.g. 5.9513397216796875, are all this case,
        # and the truncated table alone can never decide an exact value)
        v = float(w // _POW5_INT[-exp10]) / float(np.uint64(1) << np.uint64(-exp10))
        return OK_FLOAT, j, -v if neg else v, np.uint64(0)
    ok, bits = eisel_lemire(w, exp10, pow_hi, pow_lo)
    if not ok:
        return DEFERRED, j, 0.0, np.uint64(0)
    if neg:
        bits = bits | np.uint64(0x8000000000000000)
    return OK_BITS, j, 0.0, bits
