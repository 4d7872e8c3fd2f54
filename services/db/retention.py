"""How long the database keeps a survivor's face thumbnail: faces are personal data.

A responder needs the face while the person is being looked for; after that it is a record of a
person's face that nobody needs. ``dreus db serve --face-retention-s S`` deletes every thumbnail
stored more than S seconds ago (wall clock, from the row's ``updated_at``: the time it was stored,
not the world time of the sighting), checked on the writer's priority-refresh cadence; a later
sighting with a face stores a fresh one, which is kept another S. 0 keeps them for the life of the
database. An admin can also delete one survivor's thumbnail at once (``DELETE
/survivors/{id}/face``), e.g. when the person is found or asks. Face encodings (used to recognise
a person seen again) are not thumbnails and are not touched here.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime, timedelta

from sqlalchemy import delete
from sqlalchemy.orm import Session

from services.db.models import SurvivorFace


def purge_faces(sessions: Callable[[], Session], retention_s: float, now: datetime | None = None) -> int:
    """Delete the face thumbnails stored more than ``retention_s`` before ``now``; how many went."""
    cutoff = (now or datetime.now(UTC)) - timedelta(seconds=retention_s)
    with sessions() as s, s.begin():
        return s.execute(delete(SurvivorFace).where(SurvivorFace.updated_at < cutoff)).rowcount or 0


def forget_face(session: Session, survivor_id: int) -> bool:
    """Delete one survivor's thumbnail (in the caller's transaction); whether there was one."""
    return bool(session.execute(delete(SurvivorFace).where(SurvivorFace.survivor_id == survivor_id)).rowcount)
