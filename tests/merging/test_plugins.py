"""A method from another package, registered through the ``pagtm.methods`` entry point group,
runs in every command; the registry is read at call time."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

PLUGIN = textwrap.dedent('''
    """A user's method: ToMe's matching with a plain average and no proportional attention."""
    from pagtm.merging.config import Option
    from pagtm.merging.methods.tome import ToMe


    class PlainToMe(ToMe):
        name = "plaintome"
        label = "Plain ToMe"
        order = 90
        defaults = {"size_weighted": False, "prop_attn": False}
        options = {"note": Option("x", "str", "an option of the plugin's own")}
''')


def _plugin_site(tmp_path):
    site = tmp_path / "site"
    (site / "pagtm_plugin_demo-0.1.dist-info").mkdir(parents=True)
    (site / "pagtm_plugin_demo.py").write_text(PLUGIN)
    info = site / "pagtm_plugin_demo-0.1.dist-info"
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: pagtm-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[pagtm.methods]\nplaintome = pagtm_plugin_demo:PlainToMe\n")
    return site


def _pagtm(site, *args):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "pagtm.cli", *args], capture_output=True, text=True, env=env)


def test_entry_point_method_is_listed_and_runs_in_table(tmp_path, gardens):
    site = _plugin_site(tmp_path)
    listed = _pagtm(site, "methods")
    assert listed.returncode == 0, listed.stderr
    assert "plaintome: Plain ToMe  (from pagtm_plugin_demo); size_weighted=False, prop_attn=False" in listed.stdout
    assert "--opt note=...  str, default 'x'" in listed.stdout
    out = tmp_path / "out"
    res = _pagtm(site, "table", "--data", str(gardens), "--methods", "none,tome,plaintome", "--size", "70",
                 "--agg", "cls", "--limit", "6", "--batch-size", "6", "--out", str(out))
    assert res.returncode == 0, res.stderr
    rows = {row["label"]: row for row in json.loads((out / "table.json").read_text())["rows"]}
    assert set(rows) == {"baseline", "tome", "plaintome"} and rows["plaintome"]["tokens_removed"] > 0
    bad = _pagtm(site, "eval", "--data", str(gardens), "--method", "plaintome", "--opt", "note=1,2", "--limit", "2",
                 "--size", "70", "--agg", "cls", "--out", str(out))
    assert bad.returncode == 0, bad.stderr  # its own str option, parsed by its declared kind


def test_a_broken_entry_point_is_named_and_the_others_run(tmp_path):
    site = _plugin_site(tmp_path)
    info = site / "pagtm_plugin_demo-0.1.dist-info" / "entry_points.txt"
    info.write_text("[pagtm.methods]\nbroken = pagtm_plugin_missing:Nothing\n")
    res = _pagtm(site, "methods")
    assert res.returncode == 0 and "pagtm" in res.stdout
    assert "entry point broken = pagtm_plugin_missing:Nothing (pagtm.methods) could not be loaded" in res.stderr


def test_registry_is_read_at_call_time():
    import pagtm.merging as merging
    from pagtm.merging import registry
    from pagtm.merging.methods.tome import ToMe

    class Late(ToMe):
        name = "late_test_method"
        order = 99

    before = merging.METHODS
    registry.register(Late)
    try:
        assert "late_test_method" in merging.METHODS and "late_test_method" not in before
        from click.testing import CliRunner

        from pagtm.cli import main

        assert "late_test_method" in CliRunner().invoke(main, ["methods"]).output
    finally:
        registry._REGISTRY.pop("late_test_method")


@pytest.mark.parametrize("method", ["tome", "tofu", "pagtm", "pitome", "topk"])
def test_methods_declare_what_other_code_needs(method):
    from pagtm.merging import MergeConfig, registry

    cls = registry.method_class(method)
    assert cls.display_name() and cls.style is not None
    assert cls.fused_selection == (method == "pagtm")
    assert cls.importance_label(MergeConfig.from_options(method, 0.5)) == (
        "CLS attention" if method == "topk" else "importance")
    assert bool(cls.ablation) == (method == "pagtm")
