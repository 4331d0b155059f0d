"""stewartd: the control daemon.

``stewartd --config FILE [--backend sil] [--socket PATH] [--clock realtime|lockstep]`` runs the
control loop against the HAL backend and serves ``stewartctl`` on the Unix socket;
``--check`` only validates the rig and prints its summary.
"""

from __future__ import annotations

import argparse
import os
import sys

from stewartd.errors import ConfigError, StewartdError
from stewartd.runtime.logs import configure_logging

DEFAULT_SOCKET = "/run/stewartd/stewartd.sock"


def parse_sil_fault(text: str):
    """``KIND:AT_S[+DURATION_S][:LEG[:OFFSET_V]]`` to a plant Fault: ``lvdt_break:12.5:3`` (leg 3's
    LVDT breaks at 12.5 s), ``board_read_error:5+2`` (the board's reads fail from 5 s for 2 s)."""
    from hal.sil import Fault

    parts = text.split(":")
    try:
        kind = parts[0]
        at, _, duration = parts[1].partition("+")
        at_s, duration_s = float(at), float(duration) if duration else 0.0
        leg = int(parts[2]) if len(parts) > 2 and parts[2] else None
        offset = float(parts[3]) if len(parts) > 3 else 0.0
    except (IndexError, ValueError):
        raise ValueError(f"--sil-fault {text!r}: expected KIND:AT_S[+DURATION_S][:LEG[:OFFSET_V]]") from None
    return Fault(kind, at_s, leg, offset, duration_s)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stewartd", description="Stewart-platform control daemon")
    parser.add_argument("--config", required=True, help="rig configuration (TOML)")
    parser.add_argument("--backend", help="HAL backend (default: the rig file's board.backend)")
    parser.add_argument("--device", help="a hardware board's device (default: the rig file's "
                        "board.serial.device, or board.can.channel)")
    parser.add_argument("--can-interface", help="the CAN board's python-can interface: socketcan, "
                        "slcan, virtual, ... (default: the rig file's board.can.interface)")
    parser.add_argument("--socket", default=DEFAULT_SOCKET, help=f"command socket (default {DEFAULT_SOCKET})")
    parser.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--seed", type=int, default=0, help="SIL plant seed")
    parser.add_argument("--sil-fault", action="append", default=[], metavar="KIND:AT_S[+DURATION_S][:LEG]",
                        help="rehearsals and tests: inject a plant fault at a simulated time")
    parser.add_argument("--host-udp", metavar="ADDRESS:PORT",
                        help="serve the UDP host interface there (enables [host]; its protocol, "
                        "allowlist and limits stay the rig file's)")
    parser.add_argument("--check", action="store_true",
                        help="validate the configuration, print the rig summary and exit")
    args = parser.parse_args(argv)

    from stewartd.rig.config import permitted_ids, read_rig_text
    from stewartd.rig.loader import load_rig

    try:
        rig = load_rig(args.config)
        permitted_ids(rig, args.config)  # an unknown user or group stops the start here, named
    except ConfigError as err:
        print(str(err), file=sys.stderr)
        return 1
    args.backend = args.backend or rig.board.backend
    from hal.links import budget_for

    link = budget_for(rig, args.backend)  # a rate the board's link cannot carry stops here
    if link is not None and not link[0].fits:
        print(f"{args.config}: {link[1]}: {link[0].problem}", file=sys.stderr)
        return 1
    if args.check:
        from stewartd.rig.summary import format_summary, rig_summary

        print(format_summary(rig_summary(rig), args.config))
        return 0
    if args.clock == "lockstep" and args.backend != "sil":
        print("stewartd: --clock lockstep drives the simulated rig only (--backend sil)", file=sys.stderr)
        return 2
    import signal

    from stewartd.runtime.daemon import NOTED_SIGNALS

    # SIGHUP, SIGUSR1 and SIGUSR2 never end the daemon, not even while it starts (the loop
    # notes them from its first cycle on); the processes started from here inherit the
    # ignoring until they set their own
    for signum in NOTED_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    configure_logging()
    import structlog

    from stewartd.runtime.assembly import assemble
    from stewartd.runtime.daemon import Daemon, server_options
    from stewartd.runtime.frontend import FrontendError, FrontendLink

    # Start-up order: the single-instance lock and the socket first, and only then the board:
    # a second daemon must fail before it touches the hardware of the first.
    server = lock = planner = host = None
    try:
        lock = take_lock(args.socket)
        # the socket is served by the front-end process (it answers `starting` meanwhile)
        server = FrontendLink(args.socket, server_options(rig), rig.daemon.max_upload_bytes,
                              avoid_cpu=rig.loop.cpu)
        configure_logging(ship=server.ship_log)  # the front-end writes the loop's events
        removed = remove_stale_files()
        if removed:
            structlog.get_logger("stewartd").info("stale_files_removed", files=removed)
        host = open_host_endpoint(rig, args.host_udp)  # bound before the board is touched
        faults = [parse_sil_fault(f) for f in args.sil_fault]
        config_text = read_rig_text(args.config)
        planner = None
        if args.clock == "realtime":
            # plans (tens to hundreds of ms each) are made in a child process, off the loop
            from stewartd.runtime.planner import ProcessPlanner

            planner = ProcessPlanner(config_text, args.config)
        # (building takes seconds: a cold numba cache, 20 s)
        assembly = assemble(rig, args.backend, seed=args.seed, faults=faults, planner=planner,
                            lockstep=args.clock == "lockstep", device=args.device,
                            can_interface=args.can_interface)
        log = structlog.get_logger("stewartd")
        if assembly.transfer:
            log.info("transfer_controller", law=rig.controller.name, transfer="pd",
                     reason=assembly.transfer)
        disabled = getattr(assembly.loop.controller, "disabled", None)
        if disabled:  # a law's parts the rig's transducers cannot feed (hydraulic-aware)
            log.warning("controller_parts_disabled", law=assembly.loop.controller.name,
                        parts=dict(disabled))
        log.info("board_opened", backend=args.backend, lock=f"{args.socket}.lock",
                 channels=rig.channel_layout.count)
        log.info("cycle_stages", stages="compiled" if assembly.compiled else "numpy",
                 note=None if assembly.compiled else "install stewartd[fast] for the compiled ones")
        if assembly.loop.supervisor.unavailable or rig.channel_layout.missing:
            log.warning("checks_unavailable", checks=list(assembly.loop.supervisor.unavailable),
                        missing_transducers=list(rig.channel_layout.missing),
                        effect="those pressures read NaN; the checks that need them are skipped")
        daemon = Daemon(assembly, [server] if host is None else [server, host], clock=args.clock,
                        config_text=config_text)
        if host is not None:
            host.status_source = daemon.host_view
            log.info("host_interface", address=host.name, protocol=host.kind,
                     allow=sorted(host.allow), ports=sorted(host.allow_ports),
                     authenticated=host.key is not None, owner_checked=host.check_owner,
                     kernel_filter=host.kernel_filter)
            from stewartd.rig.config import host_warnings

            for key_path, text in host_warnings(rig):
                log.warning("host_config", key=key_path, warning=text)
    except (OSError, ValueError, StewartdError, FrontendError) as err:
        if host is not None:
            host.close()
        if planner is not None:
            planner.close()
        if server is not None:
            server.close()
        if lock is not None:
            os.close(lock)
        print(f"stewartd: cannot start: {err}", file=sys.stderr)
        return 1
    return daemon.run()


def open_host_endpoint(rig, address: str | None):
    """The UDP host endpoint of ``[host]`` (None when it is off and ``--host-udp`` is not given)."""
    h = rig.host
    if address is None and not h.enabled:
        return None
    bind, port = h.bind_address, h.port
    if address is not None:
        bind, sep, port_text = address.rpartition(":")
        if not sep or not port_text.isdigit() or not 0 < int(port_text) < 65536:
            raise ValueError(f"--host-udp {address!r}: expected ADDRESS:PORT, e.g. 127.0.0.1:7800")
        port = int(port_text)
    from stewartd.interfaces.endpoint import uid_permission
    from stewartd.rig.config import permitted_ids, read_host_key

    key = None
    if h.protocol == "stewartd":
        key = read_host_key(rig)
        if key is None and h.require_key:
            raise ValueError("[host] key_file: the stewartd protocol authenticates every "
                             "datagram with a host key: set key_file (openssl rand -hex 32 > "
                             "FILE; chmod 640), or, for a loopback test rig only, require_key "
                             "= false")
    if key is None and not bind.startswith("127.") and h.protocol == "stewartd":
        raise ValueError(f"[host] require_key = false is for a loopback bind only, not {bind}")
    uids, gids = permitted_ids(rig, "daemon")
    options = dict(allow=h.allow, max_datagrams_per_cycle=h.max_datagrams_per_cycle,
                   max_delay_s=h.max_delay_s, allow_ports=h.allow_ports,
                   permits_uid=uid_permission(uids, gids), max_hosts=h.max_hosts,
                   forget_after_s=h.forget_after_s)
    if h.protocol == "moog":
        from stewartd.interfaces.moog_endpoint import MoogEndpoint

        return MoogEndpoint(bind, port, envelope=h.moog, **options)
    from stewartd.interfaces.udp_host import UdpHostEndpoint

    return UdpHostEndpoint(bind, port, key=key, **options)


def take_lock(socket_path: str) -> int:
    """The single-instance lock: ``flock`` on ``SOCKET.lock`` beside the socket, held for the
    life of the process (the kernel drops it when the process dies, however it dies); the file
    holds the owner's pid. Raises ``SocketInUse`` naming the owner when another daemon has it."""
    import fcntl

    from stewartd.interfaces.unix_socket import SocketInUse

    path = f"{socket_path}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            owner = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
        finally:
            os.close(fd)
        raise SocketInUse(f"another stewartd (pid {owner}) holds {path}; is it already running?") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def remove_stale_files() -> list[str]:
    """Files a dead daemon left in shared memory (plans, run records, uploads: SIGKILL leaves
    them): removed at start."""
    try:
        from stewartd.runtime.shm import remove_stale
    except ImportError:  # pragma: no cover
        return []
    return remove_stale()


if __name__ == "__main__":
    sys.exit(main())
