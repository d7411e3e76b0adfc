"""XLA FFI handlers written in Python: numba-compiled C functions that read XLA's call frame.

A handler is a Python function, compiled as a ``numba.cfunc(HANDLER)``, taking the ``XLA_FFI_CallFrame*`` of one call
and returning a null ``XLA_FFI_Error*``. It begins with ``if answer_metadata(frame): return
ok()`` and then reads its buffers with ``arg_f32`` / ``arg_i32`` / ``ret_f32`` / ... (flat
arrays), ``arg_address`` / ``ret_address`` (raw addresses, for ``copy_bytes`` and ``prefetch``)
and ``arg_dims`` / ``ret_dims`` (shapes; ``broadcast_source`` maps batch entries under
``vmap_method="expand_dims"``), and its single array attribute with ``attr_i64``; ``Target``
makes it an FFI target for the CPU, which ``jax.ffi.ffi_call`` then calls as one operation inside
any jitted program.

Why numba instead of a C++ extension: the kernels then compile on the user's machine at first
use (and are cached on disk, ``jaxdqn.kernels.dispatch.cache_dir``), so installing jaxdqn needs no
compiler and no platform wheels. The frame layout is the C API's
(``jax.ffi.include_dir()``/xla/ffi/api/c_api.h, 64-bit), whose structs only grow at their ends;
``jaxdqn.kernels.dispatch`` registers the handlers only for the API versions this layout was checked
against, a handler reports the runtime's own API version when XLA asks, and every execution
first checks the frame it is given (``call_check``), failing the call with an XLA error
(``INVALID_ARGUMENT``, naming the target and the problem) rather than reading past a layout it
does not know.

Offsets used (in 8-byte words): call frame ``[0]`` its size, ``[1]`` extension chain, ``[2]``
api, ``[7]`` / ``[8]`` / ``[9]`` argument count, kinds, buffers, ``[12]`` / ``[13]`` / ``[14]``
the same for results, ``[17]`` / ``[18]`` / ``[20]`` for attributes; a buffer ``[0]`` its size,
``[2]`` dtype, ``[3]`` data, ``[4]`` rank, ``[5]`` dims; an array attribute ``[0]`` dtype, ``[1]``
size, ``[2]`` data; the api ``[6]`` ``XLA_FFI_Error_Create``, its version its int32s 8 and 9.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading
from typing import Any

import jax
import numba
import numpy as np
from llvmlite import ir
from numba import carray, cfunc, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from jaxdqn.kernels import dispatch

HANDLER = types.voidptr(types.voidptr)  # XLA_FFI_Error* (XLA_FFI_CallFrame*)
METADATA_EXTENSION = 1  # XLA_FFI_Extension_Metadata
HEADER_API_VERSION = (0, 3)  # XLA_FFI_API_MAJOR, _MINOR of the header the offsets were read from
FRAME_BYTES = 21 * 8  # the call frame up to its attributes' values, the last word read
BUFFER_BYTES = 6 * 8  # XLA_FFI_Buffer up to its dims
BUFFER_KIND = ARRAY_KIND = 1  # XLA_FFI_ArgType_BUFFER, XLA_FFI_RetType_BUFFER, XLA_FFI_AttrType_ARRAY
INVALID_ARGUMENT = 3  # XLA_FFI_Error_Code
# XLA_FFI_DataType codes of the operands the handlers read; ANY: a buffer read as raw bytes
S32, S64, U32, F32, ANY = 4, 5, 8, 11, -1


def _pointer_from_address(typingctx, address):
    """``void*`` from an integer address."""

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return types.voidptr(address), codegen


def _null_pointer(typingctx):
    """A null ``void*``: the FFI's "no error"."""

    def codegen(context, builder, signature, args):
        return cgutils.voidptr_t(None)

    return types.voidptr(), codegen


def _copy_bytes(typingctx, destination, source, count):
    """``memcpy(destination, source, count)`` between integer addresses."""

    def codegen(context, builder, signature, args):
        target, origin = (builder.inttoptr(address, cgutils.voidptr_t) for address in args[:2])
        cgutils.raw_memcpy(builder, target, origin, args[2], 1)
        return context.get_dummy_value()

    return types.void(destination, source, count), codegen


def _prefetch_address(typingctx, address):
    """Start loading the cache line at an integer address (``llvm.prefetch``: a read, kept in
    all cache levels); a hint, so any address is safe."""

    def codegen(context, builder, signature, args):
        word = ir.IntType(32)
        declared = ir.FunctionType(ir.VoidType(), [cgutils.voidptr_t, word, word, word])
        function = builder.module.declare_intrinsic("llvm.prefetch", [cgutils.voidptr_t], declared)
        builder.call(function, [builder.inttoptr(args[0], cgutils.voidptr_t), word(0), word(3), word(1)])
        return context.get_dummy_value()

    return types.void(address), codegen


def _create_error(typingctx, api_address, message):
    """``api->XLA_FFI_Error_Create({message, INVALID_ARGUMENT})`` for a literal ``message``:
    the ``XLA_FFI_Error*`` a handler returns to fail its call with that message."""
    if not isinstance(message, types.StringLiteral):
        return None
    text = message.literal_value

    def codegen(context, builder, signature, args):
        word, half = ir.IntType(64), ir.IntType(32)
        api = builder.inttoptr(args[0], word.as_pointer())
        create_type = ir.FunctionType(cgutils.voidptr_t, [cgutils.voidptr_t])
        create = builder.inttoptr(builder.load(builder.gep(api, [word(6)])), create_type.as_pointer())
        fields = cgutils.alloca_once(builder, ir.ArrayType(word, 4))  # XLA_FFI_Error_Create_Args
        text_address = builder.ptrtoint(context.insert_const_string(builder.module, text), word)
        for position, value in enumerate((word(28), word(0), text_address, word(INVALID_ARGUMENT))):
            builder.store(value, builder.gep(fields, [half(0), half(position)]))
        return builder.call(create, [builder.bitcast(fields, cgutils.voidptr_t)])

    return types.voidptr(api_address, message), codegen


def _is_error(typingctx, pointer):
    """Whether an ``XLA_FFI_Error*`` is non-null (a failed call)."""

    def codegen(context, builder, signature, args):
        return builder.icmp_unsigned("!=", builder.ptrtoint(args[0], ir.IntType(64)), ir.IntType(64)(0))

    return types.boolean(pointer), codegen


# numba intrinsics: called without the typing context inside compiled code
_pointer: Any = intrinsic(_pointer_from_address)
_null: Any = intrinsic(_null_pointer)
copy_bytes: Any = intrinsic(_copy_bytes)
prefetch: Any = intrinsic(_prefetch_address)
create_error: Any = intrinsic(_create_error)
failed: Any = intrinsic(_is_error)


@njit(inline="always")
def ok():
    """The handler's return value on success."""
    return _null()


@njit(inline="always")
def _words(address, count):
    return carray(_pointer(address), (count,), dtype=np.int64)


@njit(inline="always")
def answer_metadata(frame_pointer) -> bool:
    """Whether this call is XLA's metadata query (then it is answered: the runtime's API version,
    no traits) rather than an execution."""
    frame = carray(frame_pointer, (22,), dtype=np.int64)
    extension = frame[1]
    while extension != 0:
        base = _words(extension, 3)
        if base[1] & 0xFFFFFFFF == METADATA_EXTENSION:
            metadata = carray(_pointer(_words(extension, 4)[3]), (10,), dtype=np.int32)
            major, minor = HEADER_API_VERSION
            if frame[2] != 0:  # the runtime's own version, when the query carries its api
                api = carray(_pointer(frame[2]), (10,), dtype=np.int32)
                major, minor = api[8], api[9]
            metadata[6], metadata[7], metadata[8] = major, minor, 0  # major, minor, traits
            return True
        extension = base[2]
    return False


@njit(inline="always")
def _buffer(frame_pointer, table_word, position):
    frame = carray(frame_pointer, (22,), dtype=np.int64)
    return _words(_words(frame[table_word], position + 1)[position], 6)


@njit(inline="always")
def leading_size(dims, lead) -> int:
    """Product of the first ``lead`` lengths of a shape: the entries of its batch axes."""
    size = 1
    for axis in range(lead):
        size *= dims[axis]
    return size


@njit(inline="always")
def _size(buffer):
    return leading_size(_words(buffer[5], max(buffer[4], 1)), buffer[4])


def _shape_reader(table_word: int):
    """A compiled reader of the shape of one buffer of the table at frame word ``table_word``
    (arguments 9, results 14): ``reader(frame_pointer, position)``, an int64 array of its axes'
    lengths (empty for a scalar)."""

    @njit(inline="always")
    def reader(frame_pointer, position):
        buffer = _buffer(frame_pointer, table_word, position)
        return _words(buffer[5], buffer[4])

    return reader


arg_dims = _shape_reader(9)
ret_dims = _shape_reader(14)


@njit(inline="always")
def last_dim(dims) -> int:
    """Length of the last axis of a shape from ``arg_dims`` / ``ret_dims`` (1 for a scalar)."""
    return dims[dims.size - 1] if dims.size > 0 else 1


@njit(inline="always")
def broadcast_source(batch_dims, operand_dims, entry, lead) -> int:
    """Which batch entry of an operand of shape ``operand_dims`` the call's batch entry ``entry``
    reads, under ``vmap_method="expand_dims"``: every operand then has the call's ``lead``
    leading batch axes, each of the results' length ``batch_dims`` or of length 1 (broadcast);
    ``entry`` and the result count row-major."""
    source, stride = 0, 1
    for axis in range(lead - 1, -1, -1):
        index = entry % batch_dims[axis]
        entry //= batch_dims[axis]
        if operand_dims[axis] != 1:
            source += index * stride
        stride *= operand_dims[axis]
    return source


def _flat_array(table_word: int, dtype):
    """A compiled reader of one buffer of the table at frame word ``table_word`` (arguments 9,
    results 14) as a flat ``dtype`` array (row-major); ``reader(frame_pointer, position)``."""

    @njit(inline="always")
    def reader(frame_pointer, position):
        buffer = _buffer(frame_pointer, table_word, position)
        return carray(_pointer(buffer[3]), (_size(buffer),), dtype=dtype)

    return reader


def _address_reader(table_word: int):
    """A compiled reader of the data address of one buffer of the table at frame word
    ``table_word`` (for ``copy_bytes`` and ``prefetch``): ``reader(frame_pointer, position)``."""

    @njit(inline="always")
    def reader(frame_pointer, position):
        return _buffer(frame_pointer, table_word, position)[3]

    return reader


arg_address = _address_reader(9)
ret_address = _address_reader(14)


@njit(inline="always")
def start_from(out, operand):
    """Make the result ``out`` start as ``operand``: a no-op where XLA aliased the two (an
    in-place update), else a copy."""
    if out.ctypes.data != operand.ctypes.data:
        out[:] = operand


arg_f32 = _flat_array(9, np.float32)
arg_i32 = _flat_array(9, np.int32)
arg_u8 = _flat_array(9, np.uint8)
arg_u32 = _flat_array(9, np.uint32)
ret_f32 = _flat_array(14, np.float32)
ret_i32 = _flat_array(14, np.int32)


@njit(inline="always")
def attr_i64(frame_pointer):
    """The call's only attribute, an int64 array (``ffi_call(...)(..., name=np.array(...))``)."""
    frame = carray(frame_pointer, (22,), dtype=np.int64)
    array = _words(_words(frame[20], 1)[0], 3)
    return carray(_pointer(array[2]), (array[1],), dtype=np.int64)


@njit(inline="always")
def _kinds_are(frame, count_word, count, kind) -> bool:
    """Whether the frame's table at ``count_word`` (arguments 7, results 12, attributes 17) has
    ``count`` entries, all of ``kind``."""
    if frame[count_word] != count:
        return False
    kinds = carray(_pointer(frame[count_word + 1]), (count,), dtype=np.int32)
    return bool(np.all(kinds == kind))


@njit(inline="always")
def _buffer_is(address, dtype, rank, at_least, lead) -> bool:
    """Whether the ``XLA_FFI_Buffer`` at ``address`` has ``dtype`` (or any, ``ANY``) and
    ``lead + rank`` axes (at least that many with ``at_least``)."""
    buffer = _words(address, 6)
    if buffer[0] < BUFFER_BYTES or (dtype != ANY and buffer[2] & 0xFFFFFFFF != dtype):
        return False
    axes = buffer[4]
    if axes < lead + rank or (at_least == 0 and axes != lead + rank):
        return False
    return axes == 0 or buffer[5] != 0


@njit(inline="always")
def _buffers_are(frame, table_word, specs, lead) -> bool:
    for position in range(specs.shape[0]):
        address = _words(frame[table_word], position + 1)[position]
        if not _buffer_is(address, specs[position, 0], specs[position, 1], specs[position, 2], lead):
            return False
    return True


def call_check(target: str, args: tuple, results: tuple):
    """A compiled ``check(frame_pointer) -> XLA_FFI_Error*`` for the handler of ``target``: null
    when the call frame is one the handler reads, else an error naming ``target`` and the
    problem, which the handler returns at once (``if failed(error): return error``).

    ``args`` and ``results``: one ``(dtype, rank, at_least)`` per buffer, ``rank`` counting the
    operand's own axes after the batch axes that ``vmap`` gives every operand alike (the first
    result of exact rank tells how many); ``at_least=1`` makes ``rank`` a minimum (observations of any
    shape); ``dtype`` an ``XLA_FFI_DataType`` code or ``ANY``. The call must also have one
    int64 array attribute, and the frame must be at least ``FRAME_BYTES`` long.
    """
    about = f"jaxdqn CPU kernel {target}: "
    small = about + "XLA's call frame is smaller than the layout the handler reads (an XLA FFI API it was not made for)"
    arg_count = about + f"the call must have {len(args)} buffer arguments"
    ret_count = about + f"the call must have {len(results)} buffer results"
    arg_kind = about + "an argument's dtype or rank is not the one the handler reads"
    ret_kind = about + "a result's dtype or rank is not the one the handler writes"
    attribute = about + "the call must have one attribute, an int64 array"
    arg_specs, ret_specs = np.array(args, np.int64).reshape(-1, 3), np.array(results, np.int64).reshape(-1, 3)
    exact = [position for position, (_, _, at_least) in enumerate(results) if not at_least]
    if not exact:
        raise ValueError(f"target={target!r}: one result must have an exact rank (it tells the batch axes).")
    num_args, num_results, reference, reference_rank = len(args), len(results), exact[0], int(ret_specs[exact[0], 1])

    @njit(inline="always")
    def check(frame_pointer):
        frame = carray(frame_pointer, (21,), dtype=np.int64)  # only word 0 until the size is checked
        if frame[0] < FRAME_BYTES:
            return create_error(frame[2], small)
        if not _kinds_are(frame, 7, num_args, BUFFER_KIND):
            return create_error(frame[2], arg_count)
        if not _kinds_are(frame, 12, num_results, BUFFER_KIND):
            return create_error(frame[2], ret_count)
        lead = _words(_words(frame[14], reference + 1)[reference], 6)[4] - reference_rank
        if lead < 0 or not _buffers_are(frame, 9, arg_specs, lead):
            return create_error(frame[2], arg_kind)
        if not _buffers_are(frame, 14, ret_specs, lead):
            return create_error(frame[2], ret_kind)
        if not _kinds_are(frame, 17, 1, ARRAY_KIND) or _words(_words(frame[20], 1)[0], 1)[0] & 0xFFFFFFFF != S64:
            return create_error(frame[2], attribute)
        return _null()

    return check


_capsule = ctypes.pythonapi.PyCapsule_New
_capsule.restype = ctypes.py_object
_capsule.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_void_p]
_registering = threading.Lock()  # compile_ahead traces (and so registers) in a background thread


@contextlib.contextmanager
def _numba_cache_in(folder):
    """numba's disk cache in ``folder`` while a handler compiles (``numba.config.CACHE_DIR`` is
    what its cache locator reads), put back after."""
    config: Any = numba.config
    before, config.CACHE_DIR = config.CACHE_DIR, str(folder)
    try:
        yield
    finally:
        config.CACHE_DIR = before


class Target:
    """The CPU FFI target ``name``, served by ``handler`` (a Python function of the call frame,
    see the module docstring). It is compiled (cached on disk in ``dispatch.cache_dir``) and
    registered the first time ``Target.name`` is read, as ``jax.ffi.ffi_call`` needs it, so a
    run compiles only the kernels its programs use; where that fails, reading ``name`` warns
    once and raises ``dispatch.KernelUnavailable`` (``dispatch.kernel_or_definition``
    then runs the jnp definition).

    XLA has no partitioning rule for it: in a program sharded over members, XLA gathers its
    operands onto every device around the call (correct, at the cost of a copy), unless the
    program runs per device (``jax.shard_map``, as ``jaxdqn.core.per_shard`` does)."""

    def __init__(self, name: str, handler):
        self._name, self._handler = name, handler
        self._compiled: Any = None
        self._failure: str | None = None

    @property
    def name(self) -> str:
        if self._compiled is None:
            with _registering:
                if self._compiled is None and self._failure is None:
                    self._register()
            if self._failure is not None:
                dispatch.warn_once(self._failure)
                raise dispatch.KernelUnavailable(self._failure)
        return self._name

    def _register(self) -> None:
        try:
            folder = dispatch.cache_dir()
            with _numba_cache_in(folder) if folder else contextlib.nullcontext():
                compiled = cfunc(HANDLER, cache=folder is not None)(self._handler)  # kept alive: XLA calls it
            jax.ffi.register_ffi_target(self._name, _capsule(compiled.address, None, None), platform="cpu")
            self._compiled = compiled
        except Exception as error:  # whatever the cause, the definition can run instead
            self._failure = f"{self._name} could not be compiled or registered ({type(error).__name__}: {error})"
