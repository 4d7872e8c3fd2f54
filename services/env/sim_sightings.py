"""Simulated perception: the sightings a camera chain would report, made from the world's own detections.

Until the perception chain exists (and for runs without cameras), this turns what the world knows,
which survivor a UAV detected and where, into ``Sighting`` messages like perception's: the
ground position with a projection error, a face encoding that is the survivor's own plus noise (the
same person stays well under the 0.6 match distance, two people well over it), emotion scores
around the survivor's own mood, and, for a share of sightings, no face at all (seen from behind).
No survivor id travels: the database must identify people from these, as from real cameras.
Everything is drawn from seeded generators.

``dreus db feed`` uses the same people, walking on their own, as a load generator.
"""

from __future__ import annotations

import uuid

import numpy as np

from services.common import codec


class Identities:
    """Seeded people: a face encoding, a mood (emotion logits) and a position each."""

    def __init__(self, n: int, size: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.encoding = rng.normal(0.0, 0.09, (n, codec.FACE_ENCODING_DIM)).astype(np.float32)
        self.mood = rng.normal(0.0, 1.5, (n, len(codec.EMOTIONS)))
        self.pos = rng.uniform(0, size, (n, 2))
        self.size = size

    def walk(self, who: np.ndarray, rng: np.random.Generator, step_cells: float = 0.05) -> np.ndarray:
        """Move ``who`` a little (for the load generator, whose people have no world); their positions."""
        self.pos[who] = np.clip(self.pos[who] + rng.normal(0, step_cells, (len(who), 2)), 0, self.size - 1e-3)
        return self.pos[who]

    def sightings(self, who: np.ndarray, pos: np.ndarray, t: np.ndarray, uav: np.ndarray, face: np.ndarray,
                  rng: np.random.Generator, tick: int, confidence: np.ndarray | None = None
                  ) -> list[codec.Sighting]:
        """One sighting of each person in ``who``, standing at ``pos`` (cells), seen at world time ``t``."""
        n = len(who)
        seen = np.clip(np.asarray(pos, np.float64) + rng.normal(0, 0.3, (n, 2)), 0, self.size - 1e-3)
        enc = self.encoding[who] + rng.normal(0, 0.015, (n, codec.FACE_ENCODING_DIM)).astype(np.float32)
        logits = self.mood[who] + rng.normal(0, 0.3, (n, len(codec.EMOTIONS)))
        scores = np.exp(logits - logits.max(1, keepdims=True))
        scores /= scores.sum(1, keepdims=True)
        conf = 0.5 + 0.5 * rng.random(n) if confidence is None else np.clip(confidence, 0.0, 1.0)
        return [codec.Sighting(
            schema=codec.SCHEMA_VERSION, write_id=uuid.UUID(bytes=rng.bytes(16)).hex, uav_id=int(uav[i]), tick=tick,
            time_s=float(t[i]), x=float(seen[i, 0]), y=float(seen[i, 1]), confidence=float(conf[i]),
            emotion_scores=scores[i].tolist() if face[i] else [], encoding=enc[i].tolist() if face[i] else [])
            for i in range(n)]
