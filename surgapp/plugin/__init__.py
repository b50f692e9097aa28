"""The plugin layer: the contract a plugin implements (``contract``), what a run hands it (``context``),
what it draws (``visuals``) and how plugins are found (``discovery``).

The contract's names are re-exported here, so a plugin writes ``from surgapp.plugin import Plugin, Param``.
"""

from surgapp.plugin.contract import ENTRY_POINT_GROUP, DeviceRole, Param, Plugin, Results
from surgapp.plugin.visuals import Status

__all__ = ["ENTRY_POINT_GROUP", "DeviceRole", "Param", "Plugin", "Results", "Status"]
