"""Test hosts in Linux network namespaces: three "hosts" joined by veth pairs through a bridge
inside the first one, each with its own address, and a real sshd in one of them.

Needs root and ``ip netns``; :func:`unavailable` says why not, for a skip message.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

SUBNET = "10.231.{n}.{i}"


def unavailable() -> str | None:
    """None when namespaces can be made here, else the reason."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    name = f"fmprobe{uuid.uuid4().hex[:6]}"
    proc = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return f"cannot create a network namespace: {proc.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, check=False)
    return None


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(args), capture_output=True, text=True, timeout=60, check=False)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {proc.stderr.strip()}")
    return proc


def find_or_install_sshd() -> str | None:
    """The sshd binary, installing Debian's openssh-server if it is missing (CI is root)."""
    for path in ("/usr/sbin/sshd", shutil.which("sshd")):
        if path and Path(path).exists():
            return path
    if shutil.which("apt-get") is None:
        return None
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(
        ["apt-get", "update", "-qq"], capture_output=True, env=env, timeout=300, check=False
    )
    subprocess.run(
        ["apt-get", "install", "-y", "-qq", "openssh-server"],
        capture_output=True,
        env=env,
        timeout=600,
        check=False,
    )
    return "/usr/sbin/sshd" if Path("/usr/sbin/sshd").exists() else None


@dataclass
class Hosts:
    """Namespaces ``names[0..2]`` with addresses ``addresses[0..2]``; the bridge is in the first."""

    tag: str
    net: int
    names: list[str] = field(default_factory=list)
    addresses: list[str] = field(default_factory=list)
    sshd: subprocess.Popen[bytes] | None = None
    ssh_key: Path | None = None
    workdir: Path | None = None

    def exec(self, i: int, *args: str) -> list[str]:
        """A command line that runs ``args`` on host i."""
        return ["ip", "netns", "exec", self.names[i], *args]

    def veth(self, i: int) -> str:
        """The bridge side of host i's link (in host 0), where netem goes."""
        return f"{self.tag}b{i}"


def create(workdir: Path, net: int = 0) -> Hosts:
    tag = f"fm{uuid.uuid4().hex[:4]}"
    hosts = Hosts(tag=tag, net=net or (uuid.uuid4().int % 200 + 20), workdir=workdir)
    try:
        for i in range(3):
            name = f"{tag}h{i}"
            sh("ip", "netns", "add", name)
            hosts.names.append(name)
            hosts.addresses.append(SUBNET.format(n=hosts.net, i=i + 1))
            sh("ip", "-n", name, "link", "set", "lo", "up")
        h0 = hosts.names[0]
        sh("ip", "-n", h0, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", h0, "addr", "add", f"{hosts.addresses[0]}/24", "dev", "br0")
        sh("ip", "-n", h0, "link", "set", "br0", "up")
        for i in (1, 2):
            inner, outer = f"{tag}e{i}", hosts.veth(i)
            sh(
                "ip",
                "link",
                "add",
                inner,
                "netns",
                hosts.names[i],
                "type",
                "veth",
                "peer",
                "name",
                outer,
                "netns",
                h0,
            )
            sh("ip", "-n", hosts.names[i], "addr", "add", f"{hosts.addresses[i]}/24", "dev", inner)
            sh("ip", "-n", hosts.names[i], "link", "set", inner, "up")
            sh("ip", "-n", h0, "link", "set", outer, "master", "br0")
            sh("ip", "-n", h0, "link", "set", outer, "up")
        for i in (1, 2):  # every host reaches every other
            sh(*hosts.exec(0, "ping", "-c", "1", "-W", "2", hosts.addresses[i]), check=False)
        return hosts
    except Exception:
        destroy(hosts)
        raise


def start_sshd(hosts: Hosts, i: int, sshd: str) -> None:
    """A real sshd on host i, port 22, root login with a throwaway key only."""
    work = hosts.workdir
    assert work is not None
    key = work / "id_ed25519"
    sh("ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(key))
    host_key = work / "ssh_host_ed25519_key"
    sh("ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(host_key))
    auth = work / "authorized_keys"
    auth.write_text(Path(f"{key}.pub").read_text())
    auth.chmod(0o600)
    Path("/run/sshd").mkdir(mode=0o755, exist_ok=True)
    config = work / "sshd_config"
    config.write_text(
        f"ListenAddress {hosts.addresses[i]}\nPort 22\nHostKey {host_key}\n"
        f"AuthorizedKeysFile {auth}\nPermitRootLogin prohibit-password\nPasswordAuthentication no\n"
        "KbdInteractiveAuthentication no\nUsePAM no\nStrictModes no\n"
        f"PidFile {work / 'sshd.pid'}\nLogLevel INFO\n"
    )
    hosts.sshd = subprocess.Popen(
        hosts.exec(i, sshd, "-D", "-e", "-f", str(config)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    hosts.ssh_key = key
    # sshd says "Server listening on ..." once it accepts connections: wait for that line.
    ready = wait_line(hosts.sshd, b"Server listening", timeout=10)
    if not ready:
        raise RuntimeError(f"sshd on {hosts.names[i]} did not start listening within 10 s")
    probe = subprocess.run(
        hosts.exec(0, "ssh", *ssh_options(hosts), f"root@{hosts.addresses[i]}", "true"),
        capture_output=True,
        text=True,
        timeout=15,
        check=False,
    )
    if probe.returncode != 0:
        raise RuntimeError(
            f"sshd on {hosts.names[i]} did not accept the key: {probe.stderr.strip()}"
        )


def wait_line(proc: subprocess.Popen[bytes], marker: bytes, timeout: float) -> bool:
    """Read proc's stderr until a line holds ``marker``; the rest is drained in the background."""
    import queue
    import threading

    lines: queue.Queue[bytes | None] = queue.Queue()

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    end = time.monotonic() + timeout
    while True:
        try:
            line = lines.get(timeout=max(end - time.monotonic(), 0.01))
        except queue.Empty:
            return False
        if line is None:
            return False
        if marker in line:
            return True


def ssh_options(hosts: Hosts) -> list[str]:
    return [
        "-i",
        str(hosts.ssh_key),
        "-o",
        "StrictHostKeyChecking=no",
        "-o",
        "UserKnownHostsFile=/dev/null",
        "-o",
        "LogLevel=ERROR",
        "-o",
        "BatchMode=yes",
    ]


def destroy(hosts: Hosts) -> None:
    if hosts.sshd is not None and hosts.sshd.poll() is None:
        hosts.sshd.terminate()
        try:
            hosts.sshd.wait(timeout=5)
        except subprocess.TimeoutExpired:
            hosts.sshd.kill()
            hosts.sshd.wait(timeout=5)
    for name in hosts.names:
        subprocess.run(["ip", "netns", "del", name], capture_output=True, check=False)


def impair(hosts: Hosts, i: int, delay_ms: float, loss: float) -> str:
    """Delay and loss on host i's link (both directions). tc netem where the kernel has it;
    where it has not (``Specified qdisc kind is unknown``), loss alone with an nftables
    random-drop rule on the link's ingress and egress. Returns what was applied."""
    dev = hosts.veth(i)
    proc = sh(
        *hosts.exec(
            0,
            "tc",
            "qdisc",
            "add",
            "dev",
            dev,
            "root",
            "netem",
            "delay",
            f"{delay_ms:g}ms",
            "loss",
            f"{loss * 100:g}%",
        ),
        check=False,
    )
    if proc.returncode == 0:
        # and the other direction, on the far side of the link
        sh(
            *hosts.exec(
                i,
                "tc",
                "qdisc",
                "add",
                "dev",
                f"{hosts.tag}e{i}",
                "root",
                "netem",
                "delay",
                f"{delay_ms:g}ms",
                "loss",
                f"{loss * 100:g}%",
            )
        )
        return f"tc netem delay {delay_ms:g} ms, loss {loss * 100:g} % each way"
    nft = shutil.which("nft")
    if nft is None and shutil.which("apt-get"):
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(
            ["apt-get", "install", "-y", "-qq", "nftables"],
            capture_output=True,
            env=env,
            timeout=600,
            check=False,
        )
        nft = shutil.which("nft")
    if nft is None:
        raise RuntimeError(f"no tc netem ({proc.stderr.strip()}) and no nft to drop packets with")
    per_mille = round(loss * 1000)
    rules = (
        "table netdev formation_impair {\n"
        f"  chain in {{ type filter hook ingress device {dev} priority 0; "
        f"numgen random mod 1000 < {per_mille} counter drop; }}\n"
        f"  chain out {{ type filter hook egress device {dev} priority 0; "
        f"numgen random mod 1000 < {per_mille} counter drop; }}\n"
        "}\n"
    )
    load_nft(hosts, nft, "impair", rules)
    return (
        f"loss {loss * 100:g} % each way (nftables random drop); no delay: this kernel has no "
        f"tc netem ({proc.stderr.strip()})"
    )


def load_nft(hosts: Hosts, nft: str, name: str, rules: str) -> None:
    """Load an nftables ruleset in host 0 (written to ``NAME.nft`` in the work directory)."""
    path = (hosts.workdir or Path("/tmp")) / f"{name}.nft"
    path.write_text(rules)
    sh(*hosts.exec(0, nft, "-f", str(path)))


def impairment_drops(hosts: Hosts, i: int) -> int:
    """Packets dropped so far by the impairment of host i's link, both ways, from the kernel's
    own counters: netem's ``dropped`` (``tc -s qdisc``) or the nftables rules' counters."""
    total = 0
    for j, dev in ((0, hosts.veth(i)), (i, f"{hosts.tag}e{i}")):
        out = sh(*hosts.exec(j, "tc", "-s", "-j", "qdisc", "show", "dev", dev)).stdout
        total += sum(
            int(q.get("drops", 0)) for q in json.loads(out or "[]") if q.get("kind") == "netem"
        )
    if shutil.which("nft"):
        proc = sh(
            *hosts.exec(0, "nft", "-j", "list", "table", "netdev", "formation_impair"), check=False
        )
        if proc.returncode == 0:
            for item in json.loads(proc.stdout)["nftables"]:
                for expr in item.get("rule", {}).get("expr", []):
                    if "counter" in expr:
                        total += int(expr["counter"]["packets"])
    return total


def clear_impairment(hosts: Hosts, i: int) -> None:
    sh(*hosts.exec(0, "tc", "qdisc", "del", "dev", hosts.veth(i), "root"), check=False)
    sh(*hosts.exec(i, "tc", "qdisc", "del", "dev", f"{hosts.tag}e{i}", "root"), check=False)
    if shutil.which("nft"):
        sh(*hosts.exec(0, "nft", "delete", "table", "netdev", "formation_impair"), check=False)


def cut(hosts: Hosts, a: int, b: int) -> None:
    """Drop all traffic between hosts a and b (both 1 or 2: the hosts behind the bridge), in both
    directions, with an nftables rule on the bridge's ports in host 0 (counted); host 0 still
    reaches both and they it."""
    nft = shutil.which("nft")
    if nft is None:
        raise RuntimeError("no nft to cut a link with")
    rules = (
        "table netdev formation_cut {\n"
        f"  chain from_a {{ type filter hook ingress device {hosts.veth(a)} priority 0; "
        f"ip daddr {hosts.addresses[b]} counter drop; }}\n"
        f"  chain from_b {{ type filter hook ingress device {hosts.veth(b)} priority 0; "
        f"ip daddr {hosts.addresses[a]} counter drop; }}\n"
        "}\n"
    )
    load_nft(hosts, nft, "cut", rules)


def cut_drops(hosts: Hosts) -> int:
    """Packets the cut dropped so far (its rules' counters)."""
    proc = sh(*hosts.exec(0, "nft", "-j", "list", "table", "netdev", "formation_cut"), check=False)
    if proc.returncode != 0:
        return 0
    return sum(
        int(expr["counter"]["packets"])
        for item in json.loads(proc.stdout)["nftables"]
        for expr in item.get("rule", {}).get("expr", [])
        if "counter" in expr
    )


def uncut(hosts: Hosts) -> None:
    sh(*hosts.exec(0, "nft", "delete", "table", "netdev", "formation_cut"), check=False)
