"""Policy-server sessions: what only the server keeps of one robot episode, its diffusion noise stream
and the retry cache of its last answer (the mode is the client's: every ``Act`` names it).

A repeat of the last answered ``ActRequest.sequence`` is answered from the cache, so a client that
retries after a lost reply never draws the session's noise twice. Torch-free: the noise generator
comes from the caller's ``make_generator``.
"""

from __future__ import annotations

import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from homer_client import wire
from homer_client.vocabulary import MAX_NAME_CHARS

DEFAULT_MAX_SESSIONS = 64
MAX_SESSION_ID_CHARS = MAX_NAME_CHARS


class UnknownSessionError(KeyError):
    """``get`` of a session id the store does not hold (never created, or pushed out)."""

    def __str__(self) -> str:  # KeyError's str() adds quotes around the message
        return str(self.args[0]) if self.args else "unknown session"


@dataclass
class Session:
    """The state of one client episode. Mutate it only while holding ``lock``, which serialises the
    session's calls in arrival order; calls of different sessions share no state."""

    session_id: str
    generator: Any  # the session's diffusion noise stream (torch.Generator), None without a dense policy
    last_sequence: int = 0  # ``ActRequest.sequence`` of the last answered call (0: none)
    last_response: Any = None  # its reply, answered again to a retry of the same sequence
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


class SessionStore:
    """Thread-safe LRU map ``session_id -> Session`` holding at most ``max_sessions``.

    A session pushed out by a newer ``reset`` is gone (``get`` raises :class:`UnknownSessionError`)
    and freed once a call still running on it returns; ``reset`` of an existing id replaces it with
    a fresh one (a call running on the old object finishes there)."""

    def __init__(self, make_generator: Callable[[int], Any], max_sessions: int = DEFAULT_MAX_SESSIONS) -> None:
        if max_sessions < 1:
            raise ValueError(f"max_sessions must be >= 1, got {max_sessions}")
        self.max_sessions = int(max_sessions)
        self._make_generator = make_generator
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self._lock = threading.Lock()

    def reset(self, session_id: str, seed: int) -> Session:
        """Start (or restart) a session with its noise seeded by ``seed``; ``""`` picks a new random
        id. The id is checked first: at most ``MAX_SESSION_ID_CHARS`` printable characters without
        surrounding spaces."""
        wire.check_text(session_id, "session_id", MAX_SESSION_ID_CHARS)
        if session_id != session_id.strip() or any(not c.isprintable() for c in session_id):
            raise ValueError(
                f"session_id: printable characters without surrounding spaces, got {wire.preview(session_id)}"
            )
        session = Session(session_id=session_id or uuid.uuid4().hex, generator=self._make_generator(int(seed)))
        with self._lock:
            self._sessions.pop(session.session_id, None)
            self._sessions[session.session_id] = session
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        return session

    def get(self, session_id: str) -> Session:
        """The session ``session_id``, now the most recently used one."""
        with self._lock:
            session = self._sessions.get(session_id)
            if session is None:
                raise UnknownSessionError(
                    f"unknown session {wire.preview(session_id)}: never created, or pushed out (the server keeps the "
                    f"{self.max_sessions} most recently used sessions); call Reset to start one"
                )
            self._sessions.move_to_end(session_id)
            return session

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)
