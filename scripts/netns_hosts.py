"""Hosts on a network made of Linux network namespaces: each host a namespace with its own address, all of them
plugged into one switch (a bridge in a namespace of its own), so nothing of it touches this machine's own network.

    with Hosts(["router", "learner", "actor0", "actor1"]) as hosts:
        subprocess.run(hosts.command("router", ["dcrl", "router", ...]))   # ip netns exec <namespace> dcrl router ...
        hosts.address("router")                                            # 10.203.0.1
        hosts.link_down("actor1"); ...; hosts.link_up("actor1")              # its cable pulled, then plugged back

Every namespace is named `<prefix><host>` with the prefix `dcrl-t<pid>-` (pid: this process), the switch
`<prefix>switch`. A host has one interface, `eth0`, with address <subnet>.<n>/24 (n = 1, 2, ... in the order given);
its peer is the switch's port `p-<host>` on the bridge `br0`. Both ends of every link are created inside the
namespaces, and deleting a namespace deletes its links. Each host has a /dev/shm of its own, the folder
/dev/shm/<namespace> (`command`), so that hosts share no memory. `close()` (and leaving the `with`, by an exception,
a SIGTERM or SIGINT too) deletes everything that was made. `link_down` takes the switch's port down: the host's
interface loses its carrier and packets either way are dropped without an error, as when a cable is pulled or a
switch fails; no side learns of it but by timeouts.

A process killed with SIGKILL cannot clean up: `python scripts/netns_hosts.py clean` deletes the namespaces (and
/dev/shm folders) of prefixes `dcrl-t<pid>-` whose process is gone; `down PREFIX` deletes one prefix's. Needs root
and `ip` (iproute2). Only the standard library: the tests and benchmarks/network_hosts.py load it from here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import types
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

SUBNET = "10.203.0"
"""The hosts' /24: only ever inside namespaces made here, so it cannot collide with this machine's networks."""
SWITCH = "switch"
SHARED_MEMORY = Path("/dev/shm")
PREFIX_PATTERN = re.compile(r"^dcrl-t(?P<pid>\d+)-")
IP_TIMEOUT = 30.0
"""Seconds any one `ip` command may take."""


class HostsError(RuntimeError):
    """An `ip` command failed (its command line and output in the message)."""


def unavailable() -> str | None:
    """Why namespaces cannot be made here (not root, no `ip`), or None when they can."""
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2) to make network namespaces"
    if os.geteuid() != 0:
        return "needs root to make network namespaces (ip netns add)"
    return None


def cannot_make() -> str | None:
    """`unavailable()`, else whether a namespace can really be made and deleted here (a container may refuse root
    that): the reason it cannot, or None."""
    reason = unavailable()
    if reason is not None:
        return reason
    probe = f"dcrl-t{os.getpid()}-probe"
    done = ip("netns", "add", probe, check=False)
    if done.returncode != 0:
        return f"`ip netns add` fails here: {done.stderr.strip()}"
    ip("netns", "delete", probe)
    return None


def ip(*arguments: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """`ip ARGUMENTS...`; HostsError when it fails and `check`."""
    done = subprocess.run(["ip", *arguments], capture_output=True, text=True, timeout=IP_TIMEOUT)
    if check and done.returncode != 0:
        raise HostsError(f"ip {' '.join(arguments)}: exit {done.returncode}: {done.stderr.strip()}")
    return done


def namespaces() -> list[str]:
    """The names of every network namespace `ip netns` knows."""
    return [line.split()[0] for line in ip("netns", "list").stdout.splitlines() if line.strip()]


@dataclass(frozen=True)
class Host:
    name: str
    namespace: str
    address: str
    port: str
    """Its port on the switch: the peer of its eth0."""


class Hosts:
    """The hosts `names` on one switch; a context manager that deletes every namespace it made on leaving."""

    def __init__(self, names: Sequence[str], prefix: str | None = None, subnet: str = SUBNET) -> None:
        if len(set(names)) != len(names) or SWITCH in names or not names:
            raise ValueError(f"host names must be distinct, not {SWITCH!r}, and at least one: {list(names)}")
        if len(names) > 250:
            raise ValueError("at most 250 hosts on one /24")
        self.prefix = prefix if prefix is not None else f"dcrl-t{os.getpid()}-"
        self.switch = self.prefix + SWITCH
        self.hosts: dict[str, Host] = {}
        for index, name in enumerate(names, start=1):
            port = f"p-{name}"
            if len(port) > 15 or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
                raise ValueError(f"host name {name!r}: letters, digits, '_', '.', '-', at most 13 characters")
            self.hosts[name] = Host(name, self.prefix + name, f"{subnet}.{index}", port)
        self.made: list[str] = []
        """Namespaces made so far, in order: what close() deletes."""
        self._previous_handlers: dict[int, object] = {}

    # --- making and deleting -------------------------------------------------------------------------------------

    def __enter__(self) -> Hosts:
        self._trap_signals()
        try:
            self.create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def create(self) -> None:
        self._add_namespace(self.switch)
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")
        for host in self.hosts.values():
            self._add_namespace(host.namespace)
            ip("-n", host.namespace, "link", "set", "lo", "up")
            # Both ends made where they live: no name of ours ever appears in this machine's own namespace.
            ip("link", "add", "eth0", "netns", host.namespace, "type", "veth", "peer", "name", host.port,
               "netns", self.switch)  # fmt: skip
            ip("-n", self.switch, "link", "set", host.port, "master", "br0")
            ip("-n", self.switch, "link", "set", host.port, "up")
            ip("-n", host.namespace, "addr", "add", f"{host.address}/24", "dev", "eth0")
            ip("-n", host.namespace, "link", "set", "eth0", "up")

    def _add_namespace(self, name: str) -> None:
        ip("netns", "add", name)
        self.made.append(name)
        if name != self.switch:
            folder = shared_memory(name)
            folder.mkdir()
            folder.chmod(0o1777)  # as /dev/shm itself: anyone's, each their own files

    def close(self) -> None:
        """Delete every namespace made (with it every link in it); idempotent. Processes still running in one keep
        their (now unnamed) network until they exit: stop them first."""
        errors = []
        for name in reversed(self.made):
            done = ip("netns", "delete", name, check=False)
            if done.returncode != 0 and name in namespaces():
                errors.append(f"{name}: {done.stderr.strip()}")
            shutil.rmtree(shared_memory(name), ignore_errors=True)
        self.made.clear()
        self._restore_signals()
        if errors:
            raise HostsError("could not delete " + "; ".join(errors))

    def _trap_signals(self) -> None:
        """SIGTERM and SIGHUP raise SystemExit (SIGINT raises KeyboardInterrupt already), so the `with` unwinds and
        deletes the namespaces; only in the main thread, where Python delivers signals."""
        if threading.current_thread() is not threading.main_thread():
            return

        def leave(signum: int, _frame: types.FrameType | None) -> None:
            raise SystemExit(128 + signum)

        for signum in (signal.SIGTERM, signal.SIGHUP):
            previous = signal.getsignal(signum)
            if previous in (signal.SIG_DFL, None):  # someone else's handler stays theirs
                self._previous_handlers[signum] = previous
                signal.signal(signum, leave)

    def _restore_signals(self) -> None:
        for signum, previous in self._previous_handlers.items():
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(signum, previous)  # type: ignore[arg-type]
        self._previous_handlers.clear()

    # --- using them ----------------------------------------------------------------------------------------------

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def address(self, name: str) -> str:
        return self.hosts[name].address

    def command(self, name: str, command: Sequence[str]) -> list[str]:
        """`command` run on host `name`, with the host's own /dev/shm; `ip netns exec` and the shell replace
        themselves with it, so its pid is the command's.

        `ip netns exec` runs it in a mount namespace of its own (no mount there reaches this machine's), where the
        host's folder /dev/shm/<namespace> is mounted on /dev/shm: processes of different hosts share no memory,
        as on different machines. Without that, zenoh (shared memory on by default) hands every payload over 3 kB
        from one host to another through /dev/shm, and only a reference of it crosses the network."""
        host = self.hosts[name]
        mount = 'mount --bind "$0" /dev/shm && exec "$@"'
        return ["ip", "netns", "exec", host.namespace, "sh", "-c", mount, str(shared_memory(host.namespace)), *command]

    def link_down(self, name: str) -> None:
        """Pull host `name`'s cable: its switch port goes down; packets to and from it are dropped silently."""
        ip("-n", self.switch, "link", "set", self.hosts[name].port, "down")

    def link_up(self, name: str) -> None:
        ip("-n", self.switch, "link", "set", self.hosts[name].port, "up")

    @contextlib.contextmanager
    def cut_off(self, name: str) -> Iterator[None]:
        """Host `name` off the network for the `with` block, back on afterwards whatever happened in it."""
        self.link_down(name)
        try:
            yield
        finally:
            self.link_up(name)

    def traffic(self, name: str) -> tuple[int, int]:
        """Bytes the switch has sent to host `name` and received from it so far (its port's counters)."""
        shown = json.loads(ip("-n", self.switch, "-s", "-j", "link", "show", "dev", self.hosts[name].port).stdout)
        counters = shown[0]["stats64"]
        return int(counters["tx"]["bytes"]), int(counters["rx"]["bytes"])

    def link_is_up(self, name: str) -> bool:
        shown = ip("-n", self.switch, "-o", "link", "show", self.hosts[name].port).stdout
        flags = shown.partition("<")[2].partition(">")[0].split(",")
        return "UP" in flags


def shared_memory(namespace: str) -> Path:
    """The folder that is /dev/shm for the processes of the host of `namespace`."""
    return SHARED_MEMORY / namespace


def stale_prefixes() -> list[str]:
    """Prefixes `dcrl-t<pid>-` of namespaces here whose process is gone (it died without cleaning up)."""
    found = set()
    for name in [*namespaces(), *(folder.name for folder in SHARED_MEMORY.glob("dcrl-t*-*"))]:
        match = PREFIX_PATTERN.match(name)
        if match is not None and not os.path.exists(f"/proc/{match['pid']}"):
            found.add(match.group(0))
    return sorted(found)


def delete_prefix(prefix: str) -> list[str]:
    """Delete every namespace named `<prefix>...`, and its /dev/shm folder; the names deleted."""
    deleted = []
    for name in namespaces():
        if name.startswith(prefix):
            ip("netns", "delete", name)
            deleted.append(name)
    for folder in SHARED_MEMORY.glob(f"{prefix}*"):
        shutil.rmtree(folder, ignore_errors=True)
        deleted.append(str(folder))
    return deleted


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("list", help="the namespaces of dcrl-t<pid>- prefixes, and whether their process lives")
    commands.add_parser("clean", help="delete the namespaces of prefixes whose process is gone")
    down = commands.add_parser("down", help="delete every namespace of one prefix")
    down.add_argument("prefix", help="e.g. dcrl-t1234-")
    args = parser.parse_args(argv)
    reason = unavailable()
    if reason is not None:
        print(f"error: {reason}", file=sys.stderr)
        return 2
    if args.command == "list":
        for name in namespaces():
            match = PREFIX_PATTERN.match(name)
            if match is not None:
                state = "running" if os.path.exists(f"/proc/{match['pid']}") else "gone"
                print(f"{name}  (process {match['pid']} {state})")
        return 0
    if args.command == "clean":
        prefixes = stale_prefixes()
    else:
        if not args.prefix.endswith("-") or PREFIX_PATTERN.match(args.prefix) is None:
            print("error: a prefix reads dcrl-t<pid>-", file=sys.stderr)
            return 2
        prefixes = [args.prefix]
    for prefix in prefixes:
        for name in delete_prefix(prefix):
            print(f"deleted {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
