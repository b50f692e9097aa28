"""A plugin whose run() needs a module that is missing is still listed in the window, marked broken with
the reason (issue 18 §2)."""

from __future__ import annotations

import pytest
from PySide6.QtCore import Qt

from surgapp.plugin import Plugin
from surgapp.plugin.discovery import Catalog, requirement_problem

pytestmark = pytest.mark.gui


class NeedsMissing(Plugin):
    name = "needs_missing"
    title = "Needs a missing library"
    requires = ("surgapp_no_such_library_for_the_gui_test",)

    def run(self, ctx, config):
        return {}


def test_a_broken_plugin_is_listed_with_its_reason(qtbot, session_dir, settings):
    from surgapp.gui.main_window import MainWindow
    reason = requirement_problem(NeedsMissing)
    catalog = Catalog({"needs_missing": NeedsMissing}, {}, ("needs_missing",), {"needs_missing": reason})
    win = MainWindow(catalog=catalog, settings=settings, session_dirs_=[session_dir], interactive=False)
    qtbot.addWidget(win)
    item = win.plugin_list.item(0)
    assert item.text() == "Needs a missing library  ·  needs_missing  (broken)"
    assert item.toolTip() == f"broken: {reason}" and "is not installed" in reason
    assert item.data(Qt.ItemDataRole.UserRole) == "needs_missing"
