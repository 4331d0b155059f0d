"""What the UDP host endpoints rest on below the protocol: the kernel's socket filter (foreign
datagrams dropped before they are queued) and, on loopback, who owns the sending socket.

- :func:`attach_allowlist` attaches a classic BPF program to a UDP socket that accepts only
  datagrams from the allowlisted IPv4 addresses (and source ports, when given). The kernel
  runs it before the datagram is queued, so a foreign flood neither fills the receive buffer
  nor costs the loop a read: the host's own datagrams keep their place. Linux only; elsewhere
  (or if the kernel refuses it) the endpoint's own allowlist check is what remains.
- :func:`socket_owners` reads the kernel's UDP socket table (``/proc/net/udp``, ``udp6``) for
  the sockets bound to a local sender's address and port and returns their uids: on a shared
  machine an address is not a person, but the socket behind a loopback source port has an
  owner. About 0.1 ms a look-up here, so the endpoint caches the answer per host and asks
  again at most once a second.

No state, no clock: pure functions over a socket and the kernel's tables.
"""

from __future__ import annotations

import ctypes
import ipaddress
import socket
import struct

#: SO_ATTACH_FILTER (asm-generic/socket.h)
SO_ATTACH_FILTER = 26
#: the offset that makes a BPF load read the network header (linux/filter.h SKF_NET_OFF)
_SKF_NET_OFF = -0x100000
# classic BPF opcodes (linux/bpf_common.h)
_LD_W_ABS = 0x00 | 0x00 | 0x20  # BPF_LD | BPF_W | BPF_ABS
_LD_H_ABS = 0x00 | 0x08 | 0x20  # BPF_LD | BPF_H | BPF_ABS
_JEQ_K = 0x05 | 0x10 | 0x00  # BPF_JMP | BPF_JEQ | BPF_K
_RET_K = 0x06  # BPF_RET | BPF_K
_INSN = struct.Struct("HBBI")  # struct sock_filter: code, jt, jf, k


def allowlist_program(addresses, ports=()) -> list[tuple[int, int, int, int]]:
    """The classic BPF program (a list of ``(code, jt, jf, k)``) that accepts a datagram whose
    IPv4 source is one of ``addresses`` and, when ``ports`` is not empty, whose source port is
    one of them; everything else is dropped (returns 0)."""
    addrs = [int(ipaddress.IPv4Address(a)) for a in addresses]
    ports = [int(p) for p in ports]
    if not addrs or len(addrs) > 64 or len(ports) > 64:
        raise ValueError("an allowlist of 1 to 64 addresses (and at most 64 ports)")
    # 0: load the source address; 1..n: one comparison each, a match jumps to the next stage,
    # a miss falls through to the next comparison and, after the last, onto "drop"
    n = len(addrs)
    prog: list[tuple[int, int, int, int]] = [(_LD_W_ABS, 0, 0, (_SKF_NET_OFF + 12) & 0xFFFFFFFF)]
    prog += [(_JEQ_K, n - i, 0, a) for i, a in enumerate(addrs)]
    prog.append((_RET_K, 0, 0, 0))  # drop
    if ports:  # then the source port, the UDP header's first two bytes (transport offset 0)
        m = len(ports)
        prog.append((_LD_H_ABS, 0, 0, 0))
        prog += [(_JEQ_K, m - j, 0, p) for j, p in enumerate(ports)]
        prog.append((_RET_K, 0, 0, 0))  # drop
    prog.append((_RET_K, 0, 0, 0xFFFFFFFF))  # accept, whole
    return prog


def attach_allowlist(sock: socket.socket, addresses, ports=()) -> bool:
    """Attach :func:`allowlist_program` to ``sock``; False where the kernel has no socket
    filters (not Linux) or refuses this one (the caller's own check then stands alone)."""
    prog = allowlist_program(addresses, ports)
    raw = b"".join(_INSN.pack(*insn) for insn in prog)
    buf = ctypes.create_string_buffer(raw, len(raw))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))  # struct sock_fprog
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    return True


def _hex_v4(address: str, port: int) -> str:
    return f"{int.from_bytes(socket.inet_aton(address), 'little'):08X}:{port:04X}"


def _hex_v6_mapped(address: str, port: int) -> str:
    # ::ffff:a.b.c.d as /proc/net/udp6 prints it: four little-endian 32-bit words
    raw = b"\0" * 10 + b"\xff\xff" + socket.inet_aton(address)
    words = "".join(f"{int.from_bytes(raw[i:i + 4], 'little'):08X}" for i in range(0, 16, 4))
    return f"{words}:{port:04X}"


def socket_owners(address: str, port: int, tables=("/proc/net/udp", "/proc/net/udp6")) -> list[int]:
    """The uids of the UDP sockets on this machine that a datagram from ``address:port`` can
    have come from: bound to that address and port, or to the wildcard address and that port
    (IPv4, and IPv6 sockets on the v4-mapped or the wildcard address). Empty when none is
    found (the sender has closed its socket, or is not on this machine)."""
    v4 = {_hex_v4(address, port), _hex_v4("0.0.0.0", port)}
    v6 = {_hex_v6_mapped(address, port), "0" * 32 + f":{port:04X}"}
    uids: list[int] = []
    for path, wanted in zip(tables, (v4, v6)):
        try:
            with open(path, encoding="ascii") as f:
                lines = f.read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 7 and parts[1] in wanted:
                uids.append(int(parts[7]))
    return uids
