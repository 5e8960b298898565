"""libc socket calls for numba kernels, so a driver's whole cycle-time I/O (syscalls and parsing) runs compiled.

Declared as `numba.types.ExternalFunction`: the symbol is resolved by name when the compiled code is loaded, so
kernels that call these can be cached on disk (`njit(cache=True)`); a ctypes function pointer would bake this
process's address into the cache. Linux only (`__errno_location` is glibc's accessor of errno; musl has it too).
The constants are Linux's (<sys/socket.h>, <asm-generic/errno-base.h>).
"""

from __future__ import annotations

import sys

from numba import types

from weldctl.errors import DriverError

if not sys.platform.startswith("linux"):
    # The constants and the errno accessor below are Linux's; elsewhere they would compile and then misbehave.
    raise DriverError(f"weldctl's compiled socket I/O needs Linux (this is {sys.platform}): MSG_DONTWAIT, EAGAIN "
                      "and __errno_location differ elsewhere")

MSG_DONTWAIT = 0x40
EAGAIN = 11  # == EWOULDBLOCK on Linux
EINTR = 4
SOCKADDR_MAX_BYTES = 28  # sockaddr_in6; sockaddr_in is 16

# ssize_t recvfrom(int fd, void *buf, size_t len, int flags, struct sockaddr *src, socklen_t *addrlen)
recvfrom = types.ExternalFunction(
    "recvfrom", types.intp(types.int32, types.voidptr, types.uintp, types.int32, types.voidptr, types.voidptr))
# ssize_t recv(int fd, void *buf, size_t len, int flags)
recv = types.ExternalFunction("recv", types.intp(types.int32, types.voidptr, types.uintp, types.int32))
# ssize_t send(int fd, const void *buf, size_t len, int flags)
send = types.ExternalFunction("send", types.intp(types.int32, types.voidptr, types.uintp, types.int32))
# int *__errno_location(void): read errno right after a call returned -1
errno_location = types.ExternalFunction("__errno_location", types.CPointer(types.int32)())
