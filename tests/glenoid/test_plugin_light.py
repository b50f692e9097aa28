"""The glenoid plugin's entry-point module is light: listing plugins imports no algorithm stack, and the
names its parameters offer without importing them are the pipeline's and the sweep's."""

import subprocess
import sys


def test_the_plugin_module_imports_no_algorithm_stack():
    code = ("import sys, surgapp_glenoid.plugin; "
            "print(sorted(m for m in ('cv2', 'numpy', 'scipy', 'sklearn', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_its_choice_lists_are_the_pipelines_and_the_sweeps():
    from surgapp.session.sweep import EXECUTORS
    from surgapp_glenoid import pipeline, plugin, protocol
    assert plugin.CONFIGURATIONS == pipeline.CONFIGURATIONS and plugin.EXECUTORS == EXECUTORS
    assert plugin.SVM_FACTORS == protocol.SVM_FACTORS
    assert plugin.GlenoidPlugin.requires and all(isinstance(m, str) for m in plugin.GlenoidPlugin.requires)
