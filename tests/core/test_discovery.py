"""Plugin discovery through real entry points: good plugins load, broken ones are reported by name and reason."""

import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from surgapp_testplugin.distinfo import make_dist  # noqa: E402

from surgapp.plugin.discovery import Catalog, discover  # noqa: E402
from surgapp.errors import ConfigError  # noqa: E402


@pytest.fixture
def entry_points(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(make_dist(tmp_path)))
    return tmp_path


def test_good_plugin_loads_and_broken_ones_are_reported(entry_points):
    catalog = discover()
    from surgapp_testplugin.plugin import ProbePlugin
    assert catalog.plugins["probe"] is ProbePlugin
    assert "ImportError" in catalog.errors["broken_import"] and "broken on purpose" in catalog.errors["broken_import"]
    assert "not a subclass of surgapp.plugin.Plugin" in catalog.errors["not_a_plugin"]
    assert "ModuleNotFoundError" in catalog.errors["missing_module"]
    for name in ("broken_import", "not_a_plugin", "missing_module"):
        assert name not in catalog.plugins


def test_name_mismatch_and_missing_run_are_refused(tmp_path, monkeypatch):
    mod = tmp_path / "mods"
    mod.mkdir()
    (mod / "odd_plugins.py").write_text(
        "from surgapp.plugin import Plugin\n"
        "class Named(Plugin):\n    name = 'other'\n    def run(self, ctx, config): pass\n"
        "class NoRun(Plugin):\n    name = 'norun'\n")
    make_dist(tmp_path / "d", {"named": "odd_plugins:Named", "norun": "odd_plugins:NoRun"}, name="odd")
    monkeypatch.syspath_prepend(str(mod))
    monkeypatch.syspath_prepend(str(tmp_path / "d"))
    catalog = discover()
    assert "registered as 'named'" in catalog.errors["named"]
    assert "does not implement run" in catalog.errors["norun"]


def test_plugin_that_exits_at_import_is_reported_not_fatal(tmp_path, monkeypatch):
    mod = tmp_path / "mods"
    mod.mkdir()
    (mod / "exiting_plugin.py").write_text("import sys\nsys.exit('no licence server')\n")
    make_dist(tmp_path / "d", {"exiting": "exiting_plugin:Plugin"}, name="exiting")
    monkeypatch.syspath_prepend(str(mod))
    monkeypatch.syspath_prepend(str(tmp_path / "d"))
    catalog = discover()
    assert "SystemExit: no licence server" in catalog.errors["exiting"] and "exiting" not in catalog.plugins


def test_catalog_get_lists_available_and_explains_failures(entry_points):
    catalog = discover()
    with pytest.raises(ConfigError, match=r"unknown plugin 'prob'.*did you mean 'probe'.*available plugins: .*probe"):
        catalog.get("prob")
    with pytest.raises(ConfigError, match=r"plugin 'broken_import' failed to load: .*broken on purpose"):
        catalog.get("broken_import")


def test_without_the_fixture_the_probe_is_absent():
    assert "probe" not in discover().plugins
    assert Catalog.of().plugins == {}


def test_only_loads_the_named_plugins_but_knows_the_others(entry_points):
    catalog = discover(only=["probe"])
    assert list(catalog.plugins) == ["probe"] and catalog.errors == {}
    assert {"probe", "broken_import", "not_a_plugin", "missing_module"} <= set(catalog.registered)
    with pytest.raises(ConfigError, match=r"unknown plugin 'missing_modul'.*did you mean 'missing_module'"):
        catalog.get("missing_modul")
    assert "broken_import" in discover(only=["broken_import"]).errors


def test_a_plugin_whose_run_needs_a_missing_or_broken_module_is_listed_and_marked_broken(tmp_path, monkeypatch):
    make_dist(tmp_path, {"needs_missing": "surgapp_testplugin.needy:NeedsMissing",
                         "needs_broken": "surgapp_testplugin.needy:NeedsBroken"}, name="needy")
    monkeypatch.syspath_prepend(str(tmp_path))
    catalog = discover()
    assert set(catalog.plugins) >= {"needs_missing", "needs_broken"}  # still shown, with their params
    assert "surgapp_testplugin_no_such_library, which is not installed" in catalog.broken["needs_missing"]
    # the spec check imports nothing, so the broken module is not found out until it is imported
    assert "needs_broken" not in catalog.broken and "surgapp_testplugin.broken" not in sys.modules
    checked = discover(check="import")
    assert "fails to import: ImportError: this module is broken on purpose" in checked.broken["needs_broken"]
    with pytest.raises(ConfigError, match=r"plugin 'needs_missing' is broken: its run\(\) needs "
                                          r"surgapp_testplugin_no_such_library"):
        catalog.get("needs_missing")
    assert catalog.load_s["needs_missing"] < 5.0


def test_plugins_command_shows_a_broken_plugin_with_its_reason(tmp_path, monkeypatch, capsys):
    from surgapp.cli import main
    make_dist(tmp_path, {"needs_broken": "surgapp_testplugin.needy:NeedsBroken"}, name="needy")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert main(["plugins", "--check"]) == 0
    out = capsys.readouterr().out
    assert "needs_broken: Needs a module that fails to import  [BROKEN]" in out
    assert "broken: its run() needs surgapp_testplugin.broken, which fails to import" in out
