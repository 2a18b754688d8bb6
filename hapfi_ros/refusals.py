"""Why an executor refused a sub-goal: the ``reason`` word of a ``hapfi/executed`` report (success false).

A refused sub-goal was not started (a precondition failed, the world is unchanged). The words, in order:
- ``not_in_room``: Navigate to a class this room does not have;
- ``already_holding``: Navigate to the object in hand;
- ``not_here``: PickupObject of an object that does not lie at the place in front;
- ``inside_closed``: the object (or receptacle) is behind a closed door (open it first);
- ``hand_full``: PickupObject with an object in hand;
- ``hand_empty``: PutObject, or SliceObject, with nothing in hand;
- ``not_held``: PutObject of an object other than the one in hand;
- ``not_pickupable``: PickupObject of what cannot be carried (a fixed receptacle, a fixture);
- ``no_receptacle``: PutObject without a receptacle;
- ``not_in_front``: the receptacle or object acted on is not in front of the agent;
- ``not_openable`` / ``not_toggleable`` / ``not_sliceable``: the class does not open / switch / slice;
- ``already_there``: Navigate to the place the agent stands at;
- ``already_open`` / ``already_closed`` / ``already_on`` / ``already_off``: the action would change nothing;
- ``no_knife``: SliceObject without a knife in hand.
"""

from __future__ import annotations

from hapfi_ros.errors import InvalidInput

REFUSALS: tuple[str, ...] = (
    "not_in_room", "already_holding", "not_here", "inside_closed", "hand_full", "hand_empty", "not_held",
    "not_pickupable", "no_receptacle", "not_in_front", "not_openable", "not_toggleable", "not_sliceable",
    "already_open", "already_closed", "already_on", "already_off", "no_knife", "already_there",
)


def check_refusal(reason: str) -> str:
    """``reason`` if it is one of REFUSALS, else a clear error."""
    if reason not in REFUSALS:
        raise InvalidInput(f"unknown refusal reason {reason!r:.80}; expected one of {', '.join(REFUSALS)}")
    return reason
