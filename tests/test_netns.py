"""Hosts on a network: the secured deployment across Linux network namespaces, trained to 0.9, then faults that only
a network has.

The hosts (scripts/netns_hosts.py) are `router`, `learner` (the learner and the curriculum), `actor0` and `actor1`
(one actor each) and `monitor` (a recorder of every status, and `dcrl status`), each a namespace with its own
address on one switch. `dcrl secure init` names the router's address in its certificate; every service is started
with `ip netns exec <host>` and the role config of its own (benchmarks/network_deployment.py `Deployment`).
FetchReach-v4 with the demo's settings (single-worker preset, a test every 1,000 env steps) reaches 0.9 test success
as the embedded run does; then, with the run going on:

(a) actor 1's host is off the network for 30 s (its switch port down: packets dropped, no error anywhere), pulled
    (most likely) while the actor plays an episode, and comes back: the actor rejoins, the learner never stalls
    (actor 0 goes on), and an episode sent into the dead link is counted lost, by the learner and by the actor alike
    (the ledger keeps the last sequence number of an actor it forgot after 60 s of silence, services/learner/ledger.py);
(b) the router is killed (SIGKILL) and started again: every service reconnects and the run goes on;
(c) the learner's host is cut off for 20 s while it trains and broadcasts (beyond zenoh's 10-s lease, so every
    session with it closes): the run goes on, and the actors follow the learner's newer policy afterwards.
After (b) and (c) the actors and the learner that took the curriculum for gone hold its state again within seconds
(services/runtime.py `Recall`; tests/test_rejoin.py). The run then stops cleanly, every service exiting 0.

3.5 to 6 minutes on two loaded cores, so `slow` (the two tests of the namespaces' cleanup take seconds and are
not); skipped, saying why, unless root and `ip` can make namespaces here. Every namespace is deleted when the
module ends, passed or failed (checked), and every process is killed before.

    sudo .venv/bin/python -m pytest tests/test_netns.py -m 'slow or not slow' -s -v   # -s: recovery times as they come
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from .harness import ProcessOwner, descendants, import_script, wait_until

network_deployment = import_script("benchmarks", "network_deployment")
netns_hosts = network_deployment.netns_hosts

REASON = netns_hosts.unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"hosts on a network: {REASON}")

TARGET = 0.9
SERVICES = ("learner", "curriculum", "actor0", "actor1")
ACTOR_OFF_SECONDS = 30.0
ROUTER_DOWN_SECONDS = 5.0
LEARNER_OFF_SECONDS = 20.0
"""Beyond zenoh's lease (10 s): the router closes the learner's and the curriculum's sessions, they close theirs."""


def training_config() -> Any:
    """The demo's run (scripts/demo.sh: single-worker preset, FetchReach-v4, 2 actors, a test every 1,000 env
    steps), resolved as `dcrl train` resolves it; a budget the faults cannot outlast."""
    settings = {
        "env_id": "FetchReach-v4",
        "seed": 0,
        "actor": {"n_actors": 2},
        "schedule": {"total_env_steps": 200_000, "eval_every_env_steps": 1000},
    }
    return network_deployment.run_config(settings, preset="single-worker", actors_share_machine=True)


@dataclass
class Net:
    hosts: Any
    deployment: Any
    folder: Path
    started: float = field(default_factory=time.time)
    notes: list[str] = field(default_factory=list)

    @property
    def records(self) -> Any:
        return self.deployment.records

    def note(self, text: str) -> None:
        line = f"[{time.time() - self.started:6.1f} s] {text}"
        print(line, flush=True)
        self.notes.append(line)
        (self.folder / "report.txt").write_text("\n".join(self.notes) + "\n")

    def details(self) -> str:
        newest = {
            f"{line['service']}/{line['instance']}": line["counters"]
            for line in self.records.poll()
            if line["kind"] == "status"
        }
        return f"newest statuses: {newest}\n{self.deployment.log_tails()}"

    def running(self) -> None:
        """Every service process still runs (AssertionError with the logs if one exited)."""
        for name in SERVICES:
            process = self.deployment.processes[name]
            assert process.poll() is None, f"{name} exited with {process.returncode}\n{self.details()}"

    def counter(self, service: str, name: str, instance: str | None = None, since: float = 0.0) -> float:
        value = self.records.counter(service, name, instance, since)
        return -1.0 if value is None else float(value)

    def wait(self, description: str, condition: Any, timeout: float) -> Any:
        def check() -> Any:
            self.running()
            return condition()

        return wait_until(description, check, timeout, self.details)

    def curriculum_held(self, fault: float, back: float) -> str:
        """Until the actors and the learner all hold the curriculum again, 10 s after `back` at the latest (a
        service that lost its link to the router takes the curriculum for gone, then asks for its state,
        services/runtime.py `Recall`); a note of which had dropped it since `fault` and when they held it again."""
        who = {"actor 0": ("actor", "0"), "actor 1": ("actor", "1"), "learner": ("learner", None)}

        def version(status: dict[str, Any]) -> float:
            return float(status["counters"].get("curriculum_version", -1))

        def held(service: str, instance: str | None) -> bool:
            return any(version(s) >= 0 for s in self.records.statuses(service, instance, since=back + 10))

        self.wait("the actors and the learner holding the curriculum", lambda: all(held(*w) for w in who.values()), 120)
        again: dict[str, str] = {}
        for name, (service, instance) in who.items():
            statuses = self.records.statuses(service, instance, since=fault)
            dropped = [i for i, s in enumerate(statuses) if version(s) < 0]
            if dropped:
                recovered = next((s["heard"] for s in statuses[dropped[-1] :] if version(s) >= 0), None)
                again[name] = "dropped it again since" if recovered is None else f"{recovered - back:.1f} s"
        if not again:
            return "none dropped the curriculum"
        return "dropped the curriculum and held it again: " + ", ".join(f"{n} {t}" for n, t in again.items())

    def healthy_view(self) -> dict[str, Any]:
        """`dcrl status --once --json` on the monitor host, once it is healthy with both actors (bounded)."""
        views: list[dict[str, Any]] = []

        def healthy() -> bool:
            code, view = self.deployment.status_once()
            views.append(view)
            return code == 0 and view["healthy"] and row(view, "actor")["instances"] == 2

        wait_until("dcrl status: healthy, both actors there", healthy, 120, lambda: f"{views[-3:]}\n{self.details()}")
        return views[-1]


def rollout_process(group: int) -> int:
    """The rollout process an actor group (`dcrl actor --n 1`) spawned."""
    found = [pid for pid in descendants(group) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    assert len(found) == 1, found
    return found[0]


def state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def wait_until_playing(pid: int, timeout: float, run: int = 10) -> bool:
    """Until the rollout process `pid` plays an episode: `run` samples in a row, 10 ms apart, found it running or
    runnable. Waiting for a credit, it sleeps in 2-ms steps (R now and then, at most 4 samples in a row, taking new
    weights included); an episode is a run of 20 to 40 (0.2-0.4 s, measured here), so this leaves most of the
    episode to play. False after `timeout` s."""
    deadline = time.monotonic() + timeout
    in_a_row = 0
    while time.monotonic() < deadline:
        in_a_row = in_a_row + 1 if state(pid) == "R" else 0
        if in_a_row >= run:
            return True
        time.sleep(0.01)
    return False


def row(view: dict[str, Any], service: str) -> dict[str, Any]:
    return next(entry for entry in view["services"] if entry["service"] == service)


@pytest.fixture(scope="module")
def net(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Net]:
    reason = netns_hosts.cannot_make()
    if reason is not None:
        pytest.skip(f"hosts on a network: {reason}")
    for prefix in netns_hosts.stale_prefixes():  # left by an earlier run killed with SIGKILL: its process is gone
        netns_hosts.delete_prefix(prefix)
    folder = tmp_path_factory.mktemp("netns")
    hosts = netns_hosts.Hosts(network_deployment.HOSTS)
    try:
        # Leaving: the processes are killed first (ProcessOwner), then every namespace is deleted (Hosts).
        with hosts, ProcessOwner() as owner:
            deployment = network_deployment.Deployment(hosts, folder, owner.start)
            deployment.secure()
            deployment.write_config(training_config())
            deployment.start_router()
            deployment.start_recorder()
            net = Net(hosts, deployment, folder)
            deployment.start_services(folder / "run")
            addresses = ", ".join(f"{h}={hosts.address(h)}" for h in network_deployment.HOSTS)
            net.note(f"hosts {addresses}; services started")
            yield net
            print("\n".join(["", "--- hosts on a network", *net.notes]), flush=True)
    finally:
        left = [name for name in netns_hosts.namespaces() if name.startswith(hosts.prefix)]
        left += [str(folder) for folder in netns_hosts.SHARED_MEMORY.glob(f"{hosts.prefix}*")]
        assert not left, f"namespaces or /dev/shm folders left behind: {left}"


@pytest.mark.slow
@pytest.mark.process
def test_the_secured_run_across_the_hosts_reaches_0_9(net: Net) -> None:
    run_dir = net.folder / "run"

    def reached() -> dict[str, float] | None:
        return next((row for row in network_deployment.metrics_rows(run_dir) if row["test_success"] >= TARGET), None)

    first = net.wait(f"test success {TARGET}", reached, 900)
    net.note(
        f"test success {first['test_success']:.2f} at {first['env_steps']:,.0f} env steps, "
        f"{time.time() - net.started:.0f} s after the services started"
    )
    # The learning curve in env steps does not depend on the transport: the demo reaches 0.9 within its 6,000.
    assert first["env_steps"] <= 6000, network_deployment.metrics_rows(run_dir)
    # Each service runs on its own host.
    for name, host in (("learner", "learner"), ("curriculum", "learner"), ("actor0", "actor0"), ("actor1", "actor1")):
        pid = net.deployment.processes[name].pid
        found = subprocess.run(["ip", "netns", "identify", str(pid)], capture_output=True, text=True, timeout=30)
        assert found.stdout.strip() == net.hosts[host].namespace, (name, found.stdout, found.stderr)
    view = net.healthy_view()
    assert all(entry["rejected"] == 0 for entry in view["services"]), view
    assert row(view, "learner")["lost"] == 0, view
    # The weights crossed the network (0.55 MB a broadcast), not shared memory: each host has a /dev/shm of its own.
    version = net.counter("learner", "policy_version")
    received = {host: net.hosts.traffic(host)[0] / 1e6 for host in ("actor0", "actor1")}
    assert all(megabytes > 0.5 * version * 0.55 for megabytes in received.values()), (version, received)
    net.note(f"policy v{version:.0f} at the learner; the switch delivered {received['actor0']:.0f} MB to actor 0's "
             f"host, {received['actor1']:.0f} MB to actor 1's")  # fmt: skip


@pytest.mark.slow
@pytest.mark.process
def test_an_actor_host_off_the_network_for_30_s_rejoins(net: Net) -> None:
    hosts, records = net.hosts, net.records
    steps_before = net.counter("learner", "env_steps")
    episodes_before = net.counter("actor", "episodes", "1")
    lost_before = net.counter("learner", "episodes_lost")
    written_off_before = net.counter("actor", "episodes_written_off", "1")
    # Pulled while the actor plays an episode (most likely): the episode goes into the dead link, and is lost.
    mid_episode = wait_until_playing(rollout_process(net.deployment.processes["actor1"].pid), 120)
    down = time.time()
    hosts.link_down("actor1")
    try:
        # The monitor's view while it is gone: actor 1 no longer reports, the run is still healthy with actor 0.
        _, view = net.deployment.status_once()
        assert row(view, "actor")["instances"] == 1, view
        assert row(view, "learner")["stalled_seconds"] == 0, view
        time.sleep(max(0.0, down + ACTOR_OFF_SECONDS - time.time()))
    finally:
        hosts.link_up("actor1")
    up = time.time()
    during = records.statuses("learner", since=down)
    assert max(s["counters"]["env_steps"] for s in during) > steps_before + 100, during[-3:]  # actor 0 went on
    assert all(s["counters"].get("stalled_seconds", 0) == 0 for s in during)
    assert records.newest("actor", "1", since=down + 5) is None  # cut off: not one status got through

    back = net.wait("actor 1 heard again", lambda: records.newest("actor", "1", since=up), 180)
    resumed = net.wait(
        "actor 1's episodes again",
        lambda: next(
            (s for s in records.statuses("actor", "1", since=up) if s["counters"]["episodes"] > episodes_before), None
        ),
        180,
    )
    version = net.counter("learner", "policy_version")
    following = net.wait(
        "actor 1 on the learner's current policy",
        lambda: next(
            (s for s in records.statuses("actor", "1", since=up) if s["counters"]["policy_version"] >= version), None
        ),
        180,
    )
    net.note(
        f"(a) actor 1 off for {up - down:.0f} s; heard again {back['heard'] - up:.1f} s after its link came up, "
        f"a new episode {resumed['heard'] - up:.1f} s after, on the learner's policy v{version:.0f} "
        f"{following['heard'] - up:.1f} s after; the learner went on from {steps_before:,.0f} to "
        f"{max(s['counters']['env_steps'] for s in during):,.0f} env steps meanwhile, never stalled; "
        f"{net.curriculum_held(down, up)}"
    )

    # The actor writes off the episodes it sent that never arrived (after 10 s, once credits come again); the
    # learner counts each as lost when the actor's next episode arrives (a gap in its sequence numbers).
    def written_off() -> float:
        return net.counter("actor", "episodes_written_off", "1", since=up) - written_off_before

    def lost() -> float:
        return net.counter("learner", "episodes_lost", since=up) - lost_before

    # By its new episode the actor has written off what it lost (the first credits after it rejoined showed it
    # missing); the learner counts it with that episode. The cut caught an episode in play unless the busy spell
    # seen was the actor taking new weights (0.55 MB decoded and built): then nothing was lost, and both say 0.
    net.wait("the learner counting what actor 1 wrote off", lambda: lost() >= written_off(), 120)
    assert lost() == written_off(), (lost(), written_off())
    view = net.healthy_view()
    assert row(view, "learner")["lost"] == lost_before + lost(), view
    net.note(
        f"(a) cut {'while actor 1 was busy' if mid_episode else 'while actor 1 waited for credits'}: lost episodes: "
        f"the learner counts {lost():.0f} (dcrl status: lost {row(view, 'learner')['lost']}), actor 1 wrote off "
        f"{written_off():.0f}; dcrl status: healthy, 2 actors"
    )


@pytest.mark.slow
@pytest.mark.process
def test_the_router_killed_and_started_again(net: Net) -> None:
    records = net.records
    steps_before = net.counter("learner", "env_steps")
    episodes_before = {i: net.counter("actor", "episodes", i) for i in ("0", "1")}
    killed = time.time()
    net.deployment.kill("router")
    time.sleep(ROUTER_DOWN_SECONDS)
    net.deployment.start_router()
    restarted = time.time()

    def later(service: str, name: str, above: float, instance: str | None = None):
        def found() -> dict[str, Any] | None:
            statuses = records.statuses(service, instance, since=restarted)
            return next((s for s in statuses if s["counters"].get(name, -1) > above), None)

        return found

    learner = net.wait("the learner training on", later("learner", "env_steps", steps_before), 180)
    actors = {
        i: net.wait(f"actor {i}'s episodes", later("actor", "episodes", episodes_before[i], i), 180) for i in ("0", "1")
    }
    curriculum = net.wait("the curriculum heard", lambda: records.newest("curriculum", since=restarted), 180)
    version = learner["counters"]["policy_version"]
    net.wait("both actors on the learner's newer policy",
             lambda: all(later("actor", "policy_version", version - 1, i)() for i in ("0", "1")), 180)  # fmt: skip
    curriculum_note = net.curriculum_held(killed, restarted)
    net.note(
        f"(b) router killed, started again {restarted - killed:.0f} s later (listening); after that: the learner "
        f"inserting {learner['heard'] - restarted:.1f} s, the curriculum heard "
        f"{curriculum['heard'] - restarted:.1f} s, "
        f"actors' new episodes {actors['0']['heard'] - restarted:.1f} s and {actors['1']['heard'] - restarted:.1f} s; "
        f"{curriculum_note}"
    )
    net.healthy_view()


@pytest.mark.slow
@pytest.mark.process
def test_the_learner_host_cut_off_mid_broadcast(net: Net) -> None:
    hosts, records = net.hosts, net.records
    version_before = net.counter("learner", "policy_version")
    incarnation = net.counter("learner", "incarnation")
    down = time.time()
    hosts.link_down("learner")
    try:
        time.sleep(LEARNER_OFF_SECONDS)
    finally:
        hosts.link_up("learner")
    up = time.time()
    first = net.wait("the learner heard again", lambda: records.newest("learner", since=up), 180)
    # It trained and broadcast while cut off: those broadcasts were lost on the way (the actors, cut from it, were
    # waiting for credits).
    assert first["counters"]["policy_version"] > version_before, (version_before, first)
    assert first["counters"]["incarnation"] == incarnation  # the same learner, not a restart
    steps = first["counters"]["env_steps"]
    inserting = net.wait(
        "the learner inserting again",
        lambda: next((s for s in records.statuses("learner", since=up) if s["counters"]["env_steps"] > steps), None),
        180,
    )
    version = inserting["counters"]["policy_version"]

    def follows(instance: str) -> dict[str, Any] | None:
        return next(
            (
                s
                for s in records.statuses("actor", instance, since=up)
                if s["counters"]["policy_version"] >= version and s["counters"]["learner_incarnation"] == incarnation
            ),
            None,
        )

    followed = {
        i: net.wait(f"actor {i} on the learner's policy v{version:.0f}", lambda i=i: follows(i), 180) for i in "01"
    }
    net.wait("the curriculum heard again", lambda: records.newest("curriculum", since=up), 180)
    curriculum_note = net.curriculum_held(down, up)
    net.note(
        f"(c) learner host off for {up - down:.0f} s while it broadcast v{version_before:.0f} to "
        f"v{first['counters']['policy_version']:.0f}; heard again {first['heard'] - up:.1f} s after its link came up, "
        f"inserting {inserting['heard'] - up:.1f} s after, both actors on v{version:.0f} "
        f"{max(f['heard'] for f in followed.values()) - up:.1f} s after; {curriculum_note}"
    )
    net.healthy_view()


@pytest.mark.slow
@pytest.mark.process
def test_every_service_stops_cleanly_after_the_faults(net: Net) -> None:
    rows = network_deployment.metrics_rows(net.folder / "run")
    tests = ", ".join(f"{row['test_success']:.1f}" for row in rows)
    codes = net.deployment.interrupt(list(SERVICES))
    assert codes == dict.fromkeys(SERVICES, 0), f"{codes}\n{net.deployment.log_tails()}"
    net.deployment.interrupt(["recorder", "router"], timeout=30)
    net.note(
        f"stopped cleanly at {rows[-1]['env_steps']:,.0f} env steps, test success {rows[-1]['test_success']:.2f}; "
        f"tests: {tests}"
    )
    assert rows[-1]["test_success"] >= TARGET - 0.2, rows  # still a trained policy after the faults


MAKER = """
import os, signal, sys, time
sys.path.insert(0, sys.argv[1])
import netns_hosts
how = sys.argv[2]
with netns_hosts.Hosts(["a", "b"]) as hosts:
    print(hosts.prefix, flush=True)
    if how == "exception":
        raise RuntimeError("a test failing while the hosts are up")
    time.sleep(120)  # until the SIGTERM
"""


@pytest.mark.parametrize("how", ["exception", "sigterm"])
def test_every_namespace_is_deleted_when_its_maker_fails_or_is_terminated(
    processes: ProcessOwner, tmp_path: Path, how: str
) -> None:
    reason = netns_hosts.cannot_make()
    if reason is not None:
        pytest.skip(f"hosts on a network: {reason}")
    scripts = Path(__file__).resolve().parents[1] / "scripts"
    maker = processes.start(
        [sys.executable, "-c", MAKER, str(scripts), how], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert maker.stdout is not None
    prefix = maker.stdout.readline().strip()
    assert prefix == f"dcrl-t{maker.pid}-", prefix
    if how == "sigterm":
        assert {f"{prefix}a", f"{prefix}b", f"{prefix}switch"} <= set(netns_hosts.namespaces())
        assert (netns_hosts.SHARED_MEMORY / f"{prefix}a").is_dir()
        maker.terminate()
    maker.wait(timeout=60)
    assert maker.returncode != 0
    assert not [name for name in netns_hosts.namespaces() if name.startswith(prefix)]
    assert not list(netns_hosts.SHARED_MEMORY.glob(f"{prefix}*"))  # the hosts' /dev/shm folders too
