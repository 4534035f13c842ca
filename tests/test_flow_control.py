"""Flow control that recovers: sequence-numbered credits, per-key inboxes read in turn, per-actor queues, and the
(incarnation, version) order that lets a restarted learner's weights through. Small cases checkable by hand."""

from __future__ import annotations

import numpy as np

from dcrl.core.data import Episode, NormalizerStats, PolicySnapshot
from dcrl.core.metrics import EpochTally
from dcrl.protocol import Credits
from dcrl.services.actor.service import CreditWindow
from dcrl.services.learner.ledger import EpisodeLedger
from dcrl.services.runtime import KeyedInbox, Received

from .harness import still_episode


def episode(actor_id: int, sequence: int) -> Episode:
    return still_episode(observation_dim=2, action_dim=1, policy_version=1, actor_id=actor_id, sequence=sequence)


# ------------------------------------------------------------------------------------------- the actor's window


def test_the_window_counts_unreceived_and_pending_episodes() -> None:
    window = CreditWindow(actor_id=3, window=2, lost_after=10.0)
    window.update(Credits(100, {}, {}), now=0.0)
    window.record_published(now=1.0)
    window.record_published(now=2.0)
    assert window.in_flight == 2 and not window.open
    # The learner got episode 1 and holds it back (limiter): still two in flight.
    window.update(Credits(100, {3: 1}, {3: 1}), now=2.5)
    assert window.in_flight == 2
    # Episode 1 inserted, 2 received and pending: one in flight, the window opens.
    window.update(Credits(100, {3: 2}, {3: 1}), now=3.0)
    assert window.in_flight == 1 and window.open


def test_a_lost_episode_behind_a_received_one_is_not_in_flight() -> None:
    window = CreditWindow(actor_id=0, window=2, lost_after=10.0)
    window.update(Credits(7, {}, {}), now=0.0)
    window.record_published(now=1.0)  # 1: dropped by a full inbox
    window.record_published(now=1.1)  # 2: arrives
    window.update(Credits(7, {0: 2}, {}), now=1.5)
    assert window.in_flight == 0 and window.open
    assert window.written_off == 0  # the learner counts gaps; the actor only what it writes off


def test_a_lost_last_episode_is_written_off_after_the_timeout_while_credits_arrive() -> None:
    """The stall of the flood report: both episodes of the window lost, the actor paused for good. No more."""
    window = CreditWindow(actor_id=0, window=2, lost_after=10.0)
    window.update(Credits(7, {}, {}), now=0.0)
    window.record_published(now=1.0)
    window.record_published(now=2.0)
    window.update(Credits(7, {}, {}), now=11.5)  # episode 1 is 10.5 s old, episode 2 only 9.5 s
    assert window.in_flight == 1 and window.written_off == 1 and window.open
    window.update(Credits(7, {}, {}), now=12.5)
    assert window.in_flight == 0 and window.written_off == 2


def test_held_back_episodes_are_never_written_off() -> None:
    window = CreditWindow(actor_id=0, window=2, lost_after=10.0)
    window.update(Credits(7, {}, {}), now=0.0)
    window.record_published(now=1.0)
    window.record_published(now=2.0)
    window.update(Credits(7, {0: 2}, {0: 2}), now=500.0)  # a learner far behind its ratio holds both
    assert window.in_flight == 2 and window.written_off == 0 and not window.open


def test_a_restarted_learner_starts_the_count_afresh() -> None:
    window = CreditWindow(actor_id=0, window=2, lost_after=10.0)
    window.update(Credits(7, {}, {}), now=0.0)
    window.record_published(now=1.0)
    window.record_published(now=2.0)
    assert not window.open  # the old learner died holding both
    window.update(Credits(8, {}, {}), now=3.0)  # a new incarnation has received nothing and holds nothing of ours
    assert window.in_flight == 0 and window.open
    window.record_published(now=4.0)
    window.update(Credits(8, {0: 3}, {0: 1}), now=4.5)
    assert window.in_flight == 1


def test_a_sequence_above_ours_is_an_earlier_run_of_this_actor_id() -> None:
    window = CreditWindow(actor_id=0, window=2, lost_after=10.0)
    window.update(Credits(7, {0: 900}, {}), now=0.0)
    window.record_published(now=1.0)
    window.update(Credits(7, {0: 900}, {}), now=1.2)
    assert window.in_flight == 1


# ----------------------------------------------------------------------------------------- the learner's ledger


def test_the_ledger_counts_gaps_as_lost_and_reports_credits() -> None:
    ledger = EpisodeLedger()
    for sequence in (1, 2, 5):
        assert ledger.receive(episode(4, sequence), now=0.0)
    assert ledger.lost == 2  # 3 and 4
    ledger.pop()
    assert ledger.credits(incarnation=9, now=0.0) == Credits(9, {4: 5}, {4: 2})


def test_the_ledger_inserts_actors_in_turn_so_a_flood_cannot_crowd_them_out() -> None:
    ledger = EpisodeLedger(pending_per_actor=3)
    for sequence in range(1, 101):  # a rogue floods actor id 66
        ledger.receive(episode(66, sequence), now=0.0)
    ledger.receive(episode(1, 1), now=0.0)
    ledger.receive(episode(2, 1), now=0.0)
    assert ledger.overflowed == 97  # only the rogue's queue overflowed
    taken = [ledger.pop().actor_id for _ in range(5)]
    assert taken == [66, 1, 2, 66, 66]
    assert ledger.peek() is None


def test_the_ledger_takes_a_restarted_actor_and_forgets_quiet_ones() -> None:
    ledger = EpisodeLedger(max_actors=2, quiet_after=60.0)
    ledger.receive(episode(1, 8), now=0.0)
    ledger.pop()
    ledger.receive(episode(1, 1), now=1.0)  # restarted under the same id
    assert ledger.restarts == 1 and ledger.lost == 0
    ledger.pop()
    ledger.receive(episode(2, 1), now=1.0)
    assert not ledger.receive(episode(3, 1), now=30.0)  # the table is full and nobody is quiet yet
    assert ledger.receive(episode(3, 1), now=100.0)  # actor 1 went quiet and is forgotten
    assert set(ledger.credits(1, now=100.0).received) == {2, 3}


# ------------------------------------------------------------------------------------------------- the inbox


def test_the_keyed_inbox_reads_keys_in_turn_and_bounds_each() -> None:
    inbox = KeyedInbox("test", capacity_per_key=2, max_keys=2)
    for index in range(5):
        inbox.put(Received("rogue", bytes([index])))
    inbox.put(Received("real", b"r"))
    inbox.put(Received("third", b"x"))  # a third key while two have messages waiting
    assert inbox.overflowed == 4 and len(inbox) == 3
    assert [inbox.get_nowait().key for _ in range(3)] == ["rogue", "real", "rogue"]  # type: ignore[union-attr]
    assert inbox.get(timeout=0.01) is None


# -------------------------------------------------------------------------------------------- policy versions


def test_a_restarted_learner_supersedes_the_old_one_whatever_the_versions() -> None:
    stats = NormalizerStats(np.zeros(1, np.float32), np.ones(1, np.float32))
    old = PolicySnapshot(160, {}, stats, stats, incarnation=1_000)
    restarted = PolicySnapshot(1, {}, stats, stats, incarnation=2_000)
    assert restarted.order > old.order
    assert PolicySnapshot(161, {}, stats, stats, incarnation=1_000).order > old.order


def test_the_policy_lag_averages_only_episodes_of_known_lag() -> None:
    tally = EpochTally()
    tally.add_episode(False, False, 3)
    tally.add_episode(False, False, None)  # weights of an earlier learner incarnation
    tally.add_episode(False, False, 1)
    assert tally.mean_policy_lag == 2.0
    # A checkpoint written before lag_episodes existed: every episode's lag was known then.
    old_checkpoint = {key: value for key, value in tally.state_dict().items() if key != "lag_episodes"}
    assert EpochTally.from_state(old_checkpoint).lag_episodes == 3


def test_an_actor_back_after_longer_than_the_quiet_time_still_has_its_lost_episodes_counted() -> None:
    """Its host off the network for a minute: the ledger forgets it (it leaves the credits message), but keeps its
    last sequence number, so the episode it sent into the dead link is counted lost when the next one arrives."""
    ledger = EpisodeLedger(quiet_after=60.0)
    for sequence in (1, 2):
        ledger.receive(episode(7, sequence), now=0.0)
        ledger.pop()
    # Episode 3 went into the dead link; 70 s later the actor is back.
    assert 7 not in ledger.credits(incarnation=1, now=70.0).received  # forgotten: out of the credits message
    ledger.receive(episode(7, 4), now=71.0)
    assert ledger.lost == 1 and ledger.restarts == 0
    assert ledger.credits(incarnation=1, now=71.0).received[7] == 4
    # A restart under the same id after it was forgotten is still told from a return.
    ledger.pop()
    ledger.credits(incarnation=1, now=200.0)
    ledger.receive(episode(7, 1), now=201.0)
    assert ledger.restarts == 1 and ledger.lost == 1


def test_the_ledger_keeps_at_most_max_actors_forgotten_sequences() -> None:
    ledger = EpisodeLedger(max_actors=2, quiet_after=1.0)
    for actor_id in range(5):
        ledger.receive(episode(actor_id, 5), now=float(10 * actor_id))
        ledger.pop()
        ledger.credits(incarnation=1, now=float(10 * actor_id + 5))  # each forgotten before the next comes
    ledger.receive(episode(0, 9), now=100.0)  # its record's sequence is gone: no gap known
    ledger.receive(episode(4, 9), now=100.0)  # kept: 6, 7 and 8 lost
    assert ledger.lost == 3
