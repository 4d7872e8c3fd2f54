"""Every key expression on the bus, in one place, under a mission id.

```
dreus/{m}/world/tick                env -> all        tick number, world time
dreus/{m}/uav/{id}/obs              env -> uav        observation for one UAV
dreus/{m}/uav/{id}/action           uav -> env        chosen action (a late or missing action = hover)
dreus/{m}/uav/{id}/state            env -> db, any    position, collisions, status
dreus/{m}/uav/{id}/camera           env -> perception JPEG frame + pose
dreus/{m}/uav/{id}/truth            env -> evaluation who is really in the frame (never perception's input)
dreus/{m}/perception/work/{stage}/{r}   manager -> worker   a job for replica r of a stage
dreus/{m}/perception/done/{stage}/{r}   worker -> manager   its result (returns a credit)
dreus/{m}/perception/ready/{stage}/{r}  worker -> manager   up, with this many credits
dreus/{m}/perception/persons        manager -> any    tracked person boxes of each frame
dreus/{m}/perception/faces          manager -> any    face crops of each frame
dreus/{m}/perception/stats          manager -> any    queue depth, latency, drops per stage
dreus/{m}/sightings/{role}/{id}     emotion -> db     survivor sighting
dreus/{m}/cells/{role}/{id}         env/uav -> db     covered cells
dreus/{m}/damage/{role}/{id}        env -> db         damage assessments
dreus/{m}/acks/{role}/{id}          db -> sender      write ids applied (outbox acks)
dreus/{m}/db/map                    db -> any (get)   the shared ground reward map
dreus/{m}/db/survivors              db -> any (get)   the known survivors
dreus/{m}/fl/local/{id}             uav -> aggregator local Q-network
dreus/{m}/fl/global                 aggregator -> uav global Q-network
dreus/{m}/alive/{role}/{id}         liveliness tokens: who is up
dreus/{m}/chaos/links               chaos -> all      link shaper rules in force (fault injection)
```
Writes that must reach the database (sightings, cells, damage) are put on a key that names their
sender (``.../{role}/{id}``): the database acks each one on that sender's ``acks`` key, and access
control can tell who may write what.

A mission id, role or id is 1-64 characters of letters, digits, '_' or '-': nothing that could
widen a key expression (no '*', '$', '/').
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from services.common.config import ConfigError

_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_name(what: str, value: object) -> str:
    """``value`` as a key chunk, or a ConfigError naming ``what``."""
    text = str(value)
    if not _NAME.match(text):
        raise ConfigError(f"{what}: {text!r} must be 1-64 letters, digits, '_' or '-'")
    return text


@dataclass(frozen=True)
class Keys:
    mission: str

    def __post_init__(self) -> None:
        check_name("mission", self.mission)

    @property
    def root(self) -> str:
        return f"dreus/{self.mission}"

    @property
    def tick(self) -> str:
        return f"{self.root}/world/tick"

    def uav(self, uav_id: int | str, channel: str) -> str:
        """``obs``, ``action``, ``state``, ``camera`` or ``truth`` of one UAV; ``uav_id='*'`` for all of them."""
        if channel not in ("obs", "action", "state", "camera", "truth"):
            raise ValueError(f"channel: {channel!r} is not a UAV channel")
        chunk = "*" if uav_id == "*" else check_name("uav id", uav_id)
        return f"{self.root}/uav/{chunk}/{channel}"

    @property
    def persons(self) -> str:
        return f"{self.root}/perception/persons"

    @property
    def faces(self) -> str:
        return f"{self.root}/perception/faces"

    def perception(self, channel: str, stage: str = "*", replica: int | str = "*") -> str:
        """``work``, ``done`` or ``ready`` of a perception stage's replica (``'*'``: all of them)."""
        if channel not in ("work", "done", "ready"):
            raise ValueError(f"channel: {channel!r} is not a perception channel")
        st = "*" if stage == "*" else check_name("stage", stage)
        r = "*" if replica == "*" else check_name("replica", replica)
        return f"{self.root}/perception/{channel}/{st}/{r}"

    @property
    def perception_stats(self) -> str:
        return f"{self.root}/perception/stats"

    def _sender(self, what: str, role: str, sender: int | str) -> str:
        r = "*" if role == "*" else check_name("role", role)
        s = "*" if sender == "*" else check_name("id", sender)
        return f"{self.root}/{what}/{r}/{s}"

    def sightings(self, role: str = "*", sender: int | str = "*") -> str:
        return self._sender("sightings", role, sender)

    def cells(self, role: str = "*", sender: int | str = "*") -> str:
        return self._sender("cells", role, sender)

    def damage(self, role: str = "*", sender: int | str = "*") -> str:
        return self._sender("damage", role, sender)

    def acks(self, role: str = "*", sender: int | str = "*") -> str:
        return self._sender("acks", role, sender)

    def sender_of(self, key: str) -> tuple[str, str]:
        """``(role, id)`` of the sender in a write key ``dreus/{m}/{what}/{role}/{id}``."""
        parts = str(key).split("/")
        if len(parts) != 5:
            raise ValueError(f"{key!r} is not a write key dreus/{{m}}/{{what}}/{{role}}/{{id}}")
        return parts[3], parts[4]

    @property
    def db_map(self) -> str:
        return f"{self.root}/db/map"

    @property
    def db_survivors(self) -> str:
        return f"{self.root}/db/survivors"

    def fl_local(self, uav_id: int | str = "*") -> str:
        chunk = "*" if uav_id == "*" else check_name("uav id", uav_id)
        return f"{self.root}/fl/local/{chunk}"

    @property
    def fl_global(self) -> str:
        return f"{self.root}/fl/global"

    @property
    def chaos_links(self) -> str:
        return f"{self.root}/chaos/links"

    def alive(self, role: str = "*", ident: int | str = "*") -> str:
        r = "*" if role == "*" else check_name("role", role)
        i = "*" if ident == "*" else check_name("id", ident)
        return f"{self.root}/alive/{r}/{i}"

    def last_chunk(self, key: str) -> str:
        """The last chunk of a concrete key (the id in ``.../alive/uav/7``)."""
        return str(key).rsplit("/", 1)[-1]
