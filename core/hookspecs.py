"""The hooks a loopwatch plugin can implement (pluggy).

A plugin is a module (or object) with functions marked ``@loopwatch.hookimpl`` whose
names are the hooks below. Built-in plugins are registered through exactly these hooks;
third-party packages are found through the entry-point group ``loopwatch``. The core
calls every hook with keyword arguments, so a hook can grow an argument without
breaking older plugins (pluggy passes only the arguments an implementation asks for).
"""

from __future__ import annotations

import pluggy

PROJECT_NAME = "loopwatch"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def loopwatch_register_stages(stage_kinds: tuple[str, ...]) -> list[type]:
    """Return the stage classes this plugin provides.

    ``stage_kinds``: the stage kinds this core accepts (``loopwatch.stages.STAGE_KINDS``),
    so a plugin written for a newer core can leave out a class of a kind this one does
    not know. An implementation names only the arguments it uses (pluggy passes those):
    ``def loopwatch_register_stages():`` is what most plugins write.

    Each class has the class attributes ``stage_kind`` (one of
    ``loopwatch.stages.STAGE_KINDS``) and ``stage_name`` (the name configs use with
    ``use = "..."``), a docstring whose first line is shown by ``loopwatch plugins``, and
    an ``__init__`` taking keyword parameters with defaults. The core merges the lists
    of all plugins and refuses, at start-up, two classes of the same kind and name,
    naming both plugins.
    """
