"""REST routes over the mission's alerts: the list, most urgent first, and the two transitions.

Listing needs ``reader``; acking and resolving need ``responder``. Transitions are conditional
``UPDATE ... WHERE state IN (...)``: two responders acking at once cannot both win, and the loser
sees the state the winner left (idempotent ack, or 409). A transition's webhook deliveries commit
with it, or neither does; the console hears of it on ``/events``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Body, HTTPException, Query, Request, Response
from pydantic import TypeAdapter
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from services.db.auth import Principal
from services.db.models import ALERT_STATES, Alert, Survivor, utcnow
from services.db.routes_data import (
    Db,
    Limit,
    MissionId,
    Offset,
    Reader,
    Responder,
    RowId,
    _columns,
    _json,
    _order,
    _page,
)
from services.db.schemas import AckBody, AlertOut, Page, ResolveBody, errors

router = APIRouter(responses=errors(401, 403, 422, 503))
AlertState = Literal[ALERT_STATES]
AlertSort = Literal["priority", "-priority", "id", "-id"]
_ALERTS = TypeAdapter(list[AlertOut])


@router.get("/alerts", response_model=Page[AlertOut], tags=["alerts"], summary="Alerts, most urgent first")
def list_alerts(principal: Reader, session: Db, mission: MissionId,
                state: Annotated[list[AlertState] | None, Query(description="repeatable")] = None,
                limit: Limit = 50, offset: Offset = 0, sort: AlertSort = "-priority") -> Response:
    conds = [Alert.mission == mission]
    if state:
        conds.append(Alert.state.in_(state))
    order = _order(sort, {"priority": Alert.priority, "id": Alert.id}, Alert.id)
    items, total = _page(session, Alert, select(*_columns(Alert, AlertOut)), conds, order, limit, offset, _ALERTS)
    return _json(Page[AlertOut](items=items, total=total, limit=limit, offset=offset), total)


_TRANSITIONS = {  # target state: (states it may come from, the state that is an idempotent no-op, survivor status)
    "acknowledged": (("open",), "acknowledged", "responding"),
    "resolved": (("open", "acknowledged"), None, "resolved"),
}


def _transition(session: Session, mission: str, alert_id: int, principal: Principal, note: str | None,
                target: str, request: Request) -> Alert:
    sources, noop, survivor_status = _TRANSITIONS[target]
    for _ in range(len(ALERT_STATES)):  # states only move forward: a lost race is retried at most twice
        alert = session.get(Alert, alert_id, populate_existing=True)
        if alert is None or alert.mission != mission:
            raise HTTPException(404, detail=f"no alert {alert_id} in mission {mission!r}")
        if alert.state == noop:
            if note is not None and note != alert.note:  # a silent 200 would drop the new note
                raise HTTPException(409, detail=f"alert {alert_id} is already {noop} by {alert.acknowledged_by}"
                                               f" with note {alert.note!r}: a new note goes with resolve")
            return alert
        if alert.state not in sources:
            raise HTTPException(409, detail=f"alert {alert_id} is {alert.state}: it cannot become {target}")
        who = "acknowledged" if target == "acknowledged" else "resolved"
        values = {"state": target, f"{who}_by": principal.name, f"{who}_at": utcnow()}
        if note is not None:
            values["note"] = note
        done = session.execute(update(Alert).where(Alert.id == alert_id, Alert.state.in_(sources))
                               .values(**values).execution_options(synchronize_session=False))
        if done.rowcount != 1:
            session.rollback()
            continue
        session.execute(update(Survivor).where(Survivor.id == alert.survivor_id)
                        .values(status=survivor_status).execution_options(synchronize_session=False))
        notifier = request.app.state.webhooks
        if notifier is not None:  # the deliveries commit with the transition, or neither does
            notifier.enqueue(session, mission, [session.get(Alert, alert_id, populate_existing=True)])
        session.commit()
        request.app.state.events.publish("alert", {"id": alert_id, "mission": mission, "state": target,
                                                   "by": principal.name})
        return session.get(Alert, alert_id, populate_existing=True)
    raise HTTPException(409, detail=f"alert {alert_id} changed concurrently; retry")


@router.post("/alerts/{alert_id}/ack", response_model=AlertOut, tags=["alerts"], responses=errors(400, 404, 409, 413),
             summary="Acknowledge an open alert (responder); again without a note or with the same note: "
                     "a no-op; with a different note: 409")
def ack_alert(alert_id: RowId, principal: Responder, session: Db, mission: MissionId, request: Request,
              body: Annotated[AckBody | None, Body()] = None) -> AlertOut:
    return AlertOut.model_validate(_transition(session, mission, alert_id, principal, body and body.note,
                                               "acknowledged", request))


@router.post("/alerts/{alert_id}/resolve", response_model=AlertOut, tags=["alerts"],
             responses=errors(400, 404, 409, 413),
             summary="Resolve an open or acknowledged alert (responder)")
def resolve_alert(alert_id: RowId, principal: Responder, session: Db, mission: MissionId, request: Request,
                  body: Annotated[ResolveBody | None, Body()] = None) -> AlertOut:
    return AlertOut.model_validate(_transition(session, mission, alert_id, principal, body and body.note,
                                               "resolved", request))
