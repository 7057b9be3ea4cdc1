"""What a client's view takes from a frame, and the message that brings it there from what it had.

:func:`picture` is a view's share of a frame (:class:`Picture`): for each vehicle the view shows, its
identity and its position at the view's quantum; the details of the selected vehicles (in full) and,
when the view holds no more than ``max_detail`` vehicles, of those (at the quantum); the alerts that
involve a vehicle shown. :func:`message_for` is the ``frame`` message (format in :mod:`service.stream`)
from the picture a client last received (None: nothing yet, a full frame) to this one: what is new or
changed, what is gone. Pictures and messages are cached on the frame per distinct view and, for
messages, per distinct picture received before: clients that see the same thing share one message.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from service.schemas.stream import StreamFilter
from service.stream.encode import dumps, quantum
from service.stream.frames import StreamFrame


@dataclass(eq=False)  # compared and hashed by identity: a message is cached per picture received before
class Picture:
    """What a client holds after a message: per section, key -> the JSON it was sent."""

    q_m: float | None
    identities: dict[int, str]
    positions: dict[int, str]
    details: dict[int, str]
    alerts: dict[str, str]


def _shown(frame: StreamFrame, view: StreamFilter) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(in the view, selected, shown) vehicle masks: the vehicles filter and the area; the selected
    vehicles that pass the vehicles filter, wherever they are; either."""
    n = len(frame)
    chosen = np.ones(n, dtype=bool) if view.vehicles is None else frame.matching(view.vehicles)
    in_view = chosen if view.area_enu_m is None else chosen & frame.in_area(view.area_enu_m)
    selected = chosen & frame.matching(view.selected) if view.selected else np.zeros(n, dtype=bool)
    return in_view, selected, in_view | selected


def picture(frame: StreamFrame, view: StreamFilter) -> Picture:
    """The view's share of the frame (cached per distinct view)."""
    cached = frame.cache.get(("picture", view))
    if cached is not None:
        return cached
    in_view, selected, shown = _shown(frame, view)
    q = quantum(view.m_per_px)
    keys, identities = frame.keys, frame.identities
    idx = np.flatnonzero(shown).tolist()
    details = {keys[i]: frame.detail(i, None) for i in np.flatnonzero(selected).tolist()}
    viewed = np.flatnonzero(in_view & ~selected).tolist()
    if int(in_view.sum()) <= view.max_detail:
        details.update((keys[i], frame.detail(i, q)) for i in viewed)
    alerts = {aid: text for (aid, text), (i, j) in zip(frame.alerts, frame.alert_pairs, strict=True) if (i >= 0 and shown[i]) or (j >= 0 and shown[j])}
    pic = Picture(q, {keys[i]: identities[i] for i in idx}, dict(zip((keys[i] for i in idx), frame.positions(q, idx), strict=True)), details, alerts)
    frame.cache[("picture", view)] = pic
    return pic


def _changed(new: Mapping[object, str], old: Mapping[object, str]) -> str:
    return ",".join(text for k, text in new.items() if old.get(k) != text)


def _gone(new: Mapping[object, str], old: Mapping[object, str], also: Mapping[object, str] | None = None) -> list[object]:
    return [k for k in old if k not in new and (also is None or k in also)]


def message_for(frame: StreamFrame, view: StreamFilter, have: Picture | None, skipped: int) -> tuple[str, Picture]:
    """The ``frame`` message for a client with this view that last received ``have`` (None: a full
    frame), and the picture it holds once it has it (cached per view, picture before and skipped count)."""
    key = ("message", view, have, skipped)
    cached = frame.cache.get(key)
    if cached is not None:
        return cached
    pic = picture(frame, view)
    head = dumps({"type": "frame", "seq": frame.seq, "t_s": frame.t_s, "skipped": skipped, "full": have is None, "reference": frame.reference, "q_m": pic.q_m})
    old = have or Picture(None, {}, {}, {}, {})
    removed = _gone(pic.identities, old.identities)
    details_removed = _gone(pic.details, old.details, pic.identities)  # vehicles still shown, without their details now
    alerts_removed = _gone(pic.alerts, old.alerts)
    text = (
        f'{head[:-1]},"vehicles":[{_changed(pic.identities, old.identities)}],"positions":[{_changed(pic.positions, old.positions)}],'
        f'"details":[{_changed(pic.details, old.details)}],"removed":{dumps(removed)},"details_removed":{dumps(details_removed)},'
        f'"alerts":[{_changed(pic.alerts, old.alerts)}],"alerts_removed":{dumps(alerts_removed)}}}'
    )
    frame.cache[key] = (text, pic)
    return text, pic
