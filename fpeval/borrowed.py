"""``borrowed(arr)``: an array argument of a numba kernel without its reference count.

numba counts references to every array atomically: each time a kernel passes an array to a
helper (inlined or not), the array's count is raised and lowered with locked instructions, and
in a ``prange`` loop the threads fight over the same count's cache line. In the kernels that
call helpers per box or per frame this was 40-60 % of their time. Inside a kernel, an array
argument is alive for the whole call (its caller holds it), so the kernel can use a copy of
the array structure whose ``meminfo`` is NULL: numba skips the count of such an array.

Use it only on arrays the kernel received as arguments (or allocated and keeps alive itself),
never on one that is returned or stored beyond the call.
"""

from __future__ import annotations

from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def borrowed(typingctx, arr):
    """(in a numba kernel) ``arr`` with a NULL meminfo: the same data, shape and strides."""

    def codegen(context, builder, sig, args):
        src = context.make_array(sig.args[0])(context, builder, value=args[0])
        out = context.make_array(sig.return_type)(context, builder)
        cgutils.copy_struct(out, src)
        out.meminfo = cgutils.get_null_value(out.meminfo.type)
        return out._getvalue()

    return arr(arr), codegen
