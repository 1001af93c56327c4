"""GUI callbacks that act only on a browser's own events.

viser fires `on_update` also when Python sets a widget's value (then `event.client` is None); the app's controls must
react only to what an analyst did, or every programmatic refresh would loop back into an action.
"""

from __future__ import annotations


def from_client(fn, pass_event: bool = False):
    """Wrap `fn` (called as `fn(event)` with `pass_event`, else `fn()`) so it runs only for events from a browser."""

    def cb(event):
        if event.client is None:
            return None
        return fn(event) if pass_event else fn()

    return cb


def add_key_commands(gui, keys, target) -> list:
    """Register `keys` (rows of label, hotkey, modifier, shown key, method name) as viser commands calling
    `getattr(target, method)()`; a key this viser refuses is left out. Returns the command handles."""
    handles = []
    for label, key, mod, _shown, method in keys:
        try:
            h = gui.add_command(label, hotkey=key, modifier=mod)
        except (ValueError, TypeError, AttributeError):
            continue
        h.on_trigger(lambda e, method=method: getattr(target, method)())
        handles.append(h)
    return handles
