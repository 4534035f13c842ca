"""What the learner knows of each actor's episodes: the last one received, the ones waiting, the ones lost.

Pure bookkeeping, no transport: the learner service feeds it the episodes it decoded and reads from it the next
episode to insert and the `credits` message that tells the actors what is in flight (protocol/README.md, credits).

Fairness: every actor has its own bounded queue of pending episodes and insertion takes them in turn, so a client
that floods one actor's key (or its own) fills only that queue; the real actors' episodes are inserted as before.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from dcrl.core.data import Episode
from dcrl.protocol import Credits

PENDING_PER_ACTOR = 16
"""Episodes of one actor held for insertion; a real actor has at most its credit window (2) in flight."""
MAX_ACTORS = 1024
"""Actors tracked at once; beyond it an episode of a new actor id is refused (counted) until one goes quiet."""
QUIET_AFTER_SECONDS = 60.0
"""An actor unheard this long, with nothing pending, leaves the credits message (its record is forgotten, all but
its last sequence number: an actor that comes back, its host off the network meanwhile, still has its gap counted)."""


@dataclass
class ActorRecord:
    last_sequence: int = 0
    pending: collections.deque[Episode] = field(default_factory=collections.deque)
    heard_at: float = 0.0


class EpisodeLedger:
    def __init__(
        self,
        pending_per_actor: int = PENDING_PER_ACTOR,
        max_actors: int = MAX_ACTORS,
        quiet_after: float = QUIET_AFTER_SECONDS,
    ) -> None:
        self.pending_per_actor = pending_per_actor
        self.max_actors = max_actors
        self.quiet_after = quiet_after
        self.actors: dict[int, ActorRecord] = {}
        self.overflowed = 0  # episodes refused: an actor's queue was full or too many actors
        self.lost = 0  # episodes never received: gaps in an actor's sequence numbers
        self.restarts = 0  # times an actor's sequence went back (a restarted actor reusing its id)
        # Last sequence numbers of forgotten actors, oldest first, at most max_actors of them.
        self._forgotten: collections.OrderedDict[int, int] = collections.OrderedDict()
        self._turn: collections.deque[int] = collections.deque()  # actor ids with pending episodes, in turn order

    def receive(self, episode: Episode, now: float) -> bool:
        """Queue `episode` for insertion; False (counted in `overflowed`) if its actor's queue or the table is full."""
        record = self.actors.get(episode.actor_id)
        if record is None:
            if len(self.actors) >= self.max_actors:
                self.forget_quiet(now)
            if len(self.actors) >= self.max_actors:
                self.overflowed += 1
                return False
            record = self.actors[episode.actor_id] = ActorRecord(self._forgotten.pop(episode.actor_id, 0))
        record.heard_at = now
        if episode.sequence <= record.last_sequence:
            # The sequence went back: the actor restarted under the same id and counts from 1 again.
            self.restarts += 1
        elif episode.sequence > record.last_sequence + 1 and record.last_sequence > 0:
            self.lost += episode.sequence - record.last_sequence - 1
        record.last_sequence = episode.sequence
        if len(record.pending) >= self.pending_per_actor:
            self.overflowed += 1
            return False
        if not record.pending:
            self._turn.append(episode.actor_id)
        record.pending.append(episode)
        return True

    def peek(self) -> Episode | None:
        """The next episode to insert: the oldest of the actor whose turn it is."""
        return self.actors[self._turn[0]].pending[0] if self._turn else None

    def pop(self) -> Episode:
        """Take the episode `peek` returned; that actor goes to the back of the turn order."""
        actor_id = self._turn.popleft()
        record = self.actors[actor_id]
        episode = record.pending.popleft()
        if record.pending:
            self._turn.append(actor_id)
        return episode

    def pending_count(self) -> int:
        return sum(len(record.pending) for record in self.actors.values())

    def forget_quiet(self, now: float) -> None:
        quiet = [i for i, r in self.actors.items() if not r.pending and now - r.heard_at > self.quiet_after]
        for actor_id in quiet:
            self._forgotten[actor_id] = self.actors.pop(actor_id).last_sequence
        while len(self._forgotten) > self.max_actors:
            self._forgotten.popitem(last=False)

    def credits(self, incarnation: int, now: float) -> Credits:
        self.forget_quiet(now)
        return Credits(
            learner_incarnation=incarnation,
            received={actor_id: record.last_sequence for actor_id, record in self.actors.items()},
            pending={actor_id: len(record.pending) for actor_id, record in self.actors.items() if record.pending},
        )
