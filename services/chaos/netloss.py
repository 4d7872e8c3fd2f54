"""Random packet loss below TCP, with a network namespace, a veth pair and iptables.

``tc netem`` is not available on the project's machines, and the userspace proxy
(:mod:`services.chaos.proxy`) sits above TCP, so neither can lose a packet and make TCP retransmit
it. This module builds a small private link instead::

    host  <host_ip>  [veth]  ====  [veth]  <ns_ip>  namespace NAME  (iptables: DROP with probability loss)

A process started inside the namespace (``link.wrap(argv)``) reaches the host, and a router
listening on ``host_ip``, only over that link. The DROP rules use iptables' ``statistic`` match in
random mode, so each packet is dropped with probability ``loss`` in each direction independently
(a round trip survives with ``(1 - loss) ** 2``).

Where the rules are: each direction is dropped where it is *received*, as on a lossy wire: the
namespace's INPUT chain for its veth end (host -> namespace), and the host's INPUT chain for the
host's veth end (namespace -> host). Dropping in the sender's OUTPUT chain would be simpler (all in
the namespace) but is not a lost packet: the kernel tells the sender (``sendto`` fails with EPERM,
TCP holds the segment back) instead of losing it silently. The price is one rule on the host's
firewall, in a chain of this link's own and matching only its own veth (``-i``), removed on close; a
process killed before ``close`` leaves that chain behind (``iptables -S | grep DL``), harmless since
its interface is gone with the namespace.

Only root can do this; :func:`netns_support` says whether this machine can, and why not.
``close`` deletes the veth pair and the namespace even after a failed ``open``; a process still
running inside keeps the (then nameless) namespace alive until it exits, so end those first.
"""

from __future__ import annotations

import functools
import hashlib
import ipaddress
import math
import os
import re
import shutil
import subprocess
from collections.abc import Sequence

_NAME = re.compile(r"[A-Za-z0-9_.-]{1,40}")
_CHAIN = "DREUS_LOSS"  # inside the namespace: no other name to avoid
_counter = [0]  # links opened by this process, for unique default subnets and names


class NetnsError(RuntimeError):
    """A command building or changing the link failed; the message has the command and its stderr."""


def _run(argv: Sequence[str], check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(argv), capture_output=True, text=True, timeout=30)
    if check and proc.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: {proc.stderr.strip() or f'exit code {proc.returncode}'}")
    return proc


@functools.lru_cache(maxsize=1)
def netns_support() -> tuple[bool, str]:
    """(True, "") where a lossy link can be built here, else (False, why). Cached: it creates and
    deletes a probe namespace (with one statistic rule in it), which takes ~50 ms."""
    if os.geteuid() != 0:
        return False, "not root: network namespaces and iptables need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return False, f"no `{tool}` on PATH" + (" (apt-get install iptables)" if tool == "iptables" else "")
    probe = f"dreus-probe-{os.getpid()}"
    try:
        made = _run(["ip", "netns", "add", probe], check=False)
        if made.returncode != 0:
            return False, f"netns creation failed: {made.stderr.strip()}"
        rule = _run(["ip", "netns", "exec", probe, "iptables", "-A", "OUTPUT", "-m", "statistic", "--mode", "random",
                     "--probability", "0.5", "-j", "DROP"], check=False)
        if rule.returncode != 0:
            return False, f"iptables statistic match unavailable: {rule.stderr.strip()}"
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"netns creation failed: {exc}"
    finally:
        _run(["ip", "netns", "del", probe], check=False)
    return True, ""


def _check_loss(loss: float) -> float:
    if isinstance(loss, bool) or not isinstance(loss, (int, float)) or not math.isfinite(loss) or not 0 <= loss <= 1:
        raise ValueError(f"loss: must be a number in [0, 1], got {loss!r}")
    return float(loss)


def _used_networks() -> list[ipaddress.IPv4Network]:
    """Networks already on this host (addresses and routes), so a default subnet never shadows one."""
    out: list[ipaddress.IPv4Network] = []
    for argv in (["ip", "-o", "-4", "addr", "show"], ["ip", "-4", "route", "show", "table", "all"]):
        proc = _run(argv, check=False)
        for token in re.findall(r"\b(\d+\.\d+\.\d+\.\d+(?:/\d+)?)\b", proc.stdout):
            try:
                out.append(ipaddress.ip_network(token, strict=False))
            except ValueError:
                continue
    return out


def _free_subnet() -> str:
    used = _used_networks()
    start = (os.getpid() + _counter[0]) % 256
    for i in range(256):
        net = ipaddress.ip_network(f"10.231.{(start + i) % 256}.0/30")
        if not any(net.overlaps(u) for u in used):
            return str(net)
    raise NetnsError("subnet: no free 10.231.<n>.0/30 on this host")


class LossyLink:
    """A network namespace joined to the host by a veth pair, with iptables dropping ``loss`` of the packets
    (statistic match, random mode) in both directions; a command run inside it (``wrap(argv)`` ->
    ``['ip', 'netns', 'exec', NAME, ...]``) reaches the host side at ``host_ip``. Removed on close, even
    after errors.

    ``subnet``: a private IPv4 network of at least 2 hosts for the two veth ends (default: the first free
    ``10.231.<n>.0/30``, chosen at ``open``); ``host_ip`` is its first host, ``ns_ip`` the second.
    Use a ``name`` unique to the process (e.g. with its pid): it names the namespace and, hashed, the veths.
    """

    def __init__(self, name: str, loss: float, subnet: str | None = None) -> None:
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise ValueError(f"name: 1-40 characters of [A-Za-z0-9_.-], got {name!r}")
        self.name, self.loss = name, _check_loss(loss)
        self.subnet = self._check_subnet(subnet) if subnet is not None else None
        tag = hashlib.sha256(f"{name}\x00{os.getpid()}".encode()).hexdigest()[:8]
        self.veth_host, self.veth_ns = f"dl{tag}h", f"dl{tag}n"  # interface names: 15 characters at most
        self.host_chain = f"DL{tag}"  # this link's chain on the host's firewall
        self.host_ip = self.ns_ip = ""
        self._open = False
        self._made: list[str] = []  # what open() created (netns, veth, host_chain, host_rule): all close() removes

    @staticmethod
    def _check_subnet(subnet: str) -> str:
        try:
            net = ipaddress.ip_network(subnet, strict=True)
        except ValueError as exc:
            raise ValueError(f"subnet: {exc}") from None
        if net.version != 4 or not net.is_private or net.num_addresses < 4:
            raise ValueError(f"subnet: must be a private IPv4 network of /30 or larger, got {subnet!r}")
        return str(net)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> LossyLink:
        """Build the namespace, the veth pair, the addresses and the DROP rules; on any failure,
        remove whatever was built and raise :class:`NetnsError`."""
        if self._open:
            return self
        ok, why = netns_support()
        if not ok:
            raise NetnsError(f"netns: unsupported here: {why}")
        _counter[0] += 1
        net = ipaddress.ip_network(self.subnet or _free_subnet())
        self.subnet = str(net)
        hosts = net.hosts()
        self.host_ip, self.ns_ip = str(next(hosts)), str(next(hosts))
        self._open = True  # from here on, close() has something to undo
        try:
            _run(["ip", "netns", "add", self.name])  # fails if the name is taken: someone else's is never touched
            self._made.append("netns")
            _run(["ip", "link", "add", self.veth_host, "type", "veth", "peer", "name", self.veth_ns])
            self._made.append("veth")
            _run(["ip", "link", "set", self.veth_ns, "netns", self.name])
            _run(["ip", "addr", "add", f"{self.host_ip}/{net.prefixlen}", "dev", self.veth_host])
            _run(["ip", "link", "set", self.veth_host, "up"])
            self._in_ns(["ip", "addr", "add", f"{self.ns_ip}/{net.prefixlen}", "dev", self.veth_ns])
            self._in_ns(["ip", "link", "set", self.veth_ns, "up"])
            self._in_ns(["ip", "link", "set", "lo", "up"])
            self._in_ns(["iptables", "-N", _CHAIN])
            self._in_ns(["iptables", "-A", "INPUT", "-i", self.veth_ns, "-j", _CHAIN])
            _run(["iptables", "-N", self.host_chain])
            self._made.append("host_chain")
            _run(["iptables", "-I", "INPUT", "-i", self.veth_host, "-j", self.host_chain])
            self._made.append("host_rule")
            self.set_loss(self.loss)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Delete the host's rule and chain, the veth pair (its host end takes the other with it) and the
        namespace (with its own rules), only what this link created. Safe to call twice and after a failed ``open``;
        errors are ignored on purpose (the goal is that nothing is left, not a report)."""
        if not self._open:
            return
        self._open = False
        if "host_rule" in self._made:
            _run(["iptables", "-D", "INPUT", "-i", self.veth_host, "-j", self.host_chain], check=False)
        if "host_chain" in self._made:
            _run(["iptables", "-F", self.host_chain], check=False)
            _run(["iptables", "-X", self.host_chain], check=False)
        if "veth" in self._made:
            _run(["ip", "link", "del", self.veth_host], check=False)
        if "netns" in self._made:
            _run(["ip", "netns", "del", self.name], check=False)
        self._made = []

    def __enter__(self) -> LossyLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ use
    def set_loss(self, loss: float) -> None:
        """Drop ``loss`` of the packets in each direction from now on (0: none, 1: all)."""
        loss = _check_loss(loss)
        if self._open:
            drop = ["-j", "DROP"] if loss >= 1.0 else ["-m", "statistic", "--mode", "random",
                                                       "--probability", f"{loss:.6f}", "-j", "DROP"]
            for prefix, chain in ((self.wrap([]), _CHAIN), ([], self.host_chain)):
                _run([*prefix, "iptables", "-F", chain])
                if loss > 0.0:
                    _run([*prefix, "iptables", "-A", chain, *drop])
        self.loss = loss

    def wrap(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace (its only way out is the lossy link)."""
        return ["ip", "netns", "exec", self.name, *argv]

    def dropped(self) -> int:
        """Packets dropped by the current loss rules (both directions; ``set_loss`` starts again at 0),
        from iptables' counters."""
        if not self._open:
            return 0
        total = 0
        for prefix, chain in ((self.wrap([]), _CHAIN), ([], self.host_chain)):
            out = _run([*prefix, "iptables", "-L", chain, "-n", "-v", "-x"]).stdout
            total += sum(int(line.split()[0]) for line in out.splitlines()[2:] if "DROP" in line.split())
        return total

    def _in_ns(self, argv: Sequence[str]) -> subprocess.CompletedProcess[str]:
        return _run(self.wrap(argv))
