"""SQLite journal of every ask and tell, written as it happens (stdlib sqlite3, WAL).

One row per trial, inserted when asked (status ``pending``) and updated when told. With
WAL and autocommit a ``kill -9`` loses at most the statement being written; reopening the
journal gives the told trials (never re-run) and the pending ones (re-queued).

A ``meta`` table records what the run was for (space, observations fingerprint, seed,
acquisition, ...); resuming a journal with different settings raises :class:`InputError`
naming the field instead of mixing two problems.
"""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Mapping
from typing import Any

import numpy as np

from softscope.errors import InputError

from .trials import Trial

__all__ = ["Journal"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS trials (
    trial_id INTEGER PRIMARY KEY,
    batch INTEGER NOT NULL,
    phase TEXT NOT NULL,
    params TEXT NOT NULL,
    z TEXT NOT NULL,
    status TEXT NOT NULL,
    loss REAL,
    residuals BLOB,
    reason TEXT,
    t_ask REAL, t_start REAL, t_end REAL,
    worker TEXT
);
"""


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


class Journal:
    """The evaluation journal of one inversion run.

    Parameters
    ----------
    path : str or os.PathLike
        SQLite file; created if missing, resumed if present.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        parent = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(parent):
            raise InputError(f"journal {self.path}: directory {parent} does not exist")
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            # NORMAL + WAL survives a killed process (not a power cut) and keeps tells cheap
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as e:
            raise InputError(f"journal {self.path}: not a usable SQLite file ({e})") from None

    # --------------------------------------------------------------- meta
    def meta(self) -> dict[str, Any]:
        rows = self._db.execute("SELECT key, value FROM meta").fetchall()
        return {k: json.loads(v) for k, v in rows}

    def check_or_write_meta(self, meta: Mapping[str, Any]) -> None:
        """Write ``meta`` into a fresh journal, or check an existing one agrees with it."""
        old = self.meta()
        if not old:
            with self._db:
                self._db.execute("BEGIN")
                self._db.executemany(
                    "INSERT INTO meta (key, value) VALUES (?, ?)",
                    [(k, json.dumps(v, sort_keys=True)) for k, v in meta.items()],
                )
            return
        for k, v in meta.items():
            new = json.loads(json.dumps(v, sort_keys=True))
            if k in old and old[k] != new:
                raise InputError(
                    f"journal {self.path} was written by a different run: field {k!r} is "
                    f"{old[k]!r} there, {new!r} now; use a new journal file or the same settings"
                )

    # ------------------------------------------------------------- trials
    def write(self, trial: Trial) -> None:
        """Insert or update one trial (committed before returning)."""
        res = None if trial.residuals is None else np.ascontiguousarray(
            trial.residuals, dtype="<f8").tobytes()
        self._db.execute(
            "INSERT OR REPLACE INTO trials VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (trial.trial_id, trial.batch, trial.phase,
             json.dumps({k: _jsonable(v) for k, v in trial.params.items()}),
             json.dumps([float(x) for x in trial.z]), trial.status,
             None if trial.loss is None else float(trial.loss), res, trial.reason,
             trial.t_ask, trial.t_start, trial.t_end, trial.worker),
        )

    def write_many(self, trials: list[Trial]) -> None:
        with self._db:
            self._db.execute("BEGIN")
            for t in trials:
                self.write(t)

    def load(self) -> list[Trial]:
        """All trials, ordered by id."""
        rows = self._db.execute(
            "SELECT trial_id, batch, phase, params, z, status, loss, residuals, reason, "
            "t_ask, t_start, t_end, worker FROM trials ORDER BY trial_id").fetchall()
        out = []
        for (tid, batch, phase, params, z, status, loss, res, reason, ta, ts, te, worker) in rows:
            out.append(Trial(
                trial_id=int(tid), batch=int(batch), phase=phase, params=json.loads(params),
                z=tuple(json.loads(z)), status=status, loss=loss,
                residuals=None if res is None else np.frombuffer(res, dtype="<f8").copy(),
                reason=reason, t_ask=ta, t_start=ts, t_end=te, worker=worker))
        return out

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
