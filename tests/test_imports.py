"""Importing pagtm, and drawing its figures, leaves the process's global settings as they were."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap


def test_import_and_figures_keep_matplotlibs_backend(tmp_path):
    code = textwrap.dedent(f"""
        import matplotlib
        before = matplotlib.get_backend()
        import torch
        threads = torch.get_num_threads()
        import pagtm, pagtm.viz, pagtm.cli
        from matplotlib.figure import Figure
        from pagtm.viz.save import save_figure
        fig = Figure()
        fig.subplots().plot([0, 1])
        save_figure(fig, {str(tmp_path / "f.png")!r})
        assert matplotlib.get_backend() == before, (before, matplotlib.get_backend())
        assert torch.get_num_threads() == threads
        print(before)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "MPLBACKEND": "pdf"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "pdf" and (tmp_path / "f.png").is_file() and (tmp_path / "f.svg").is_file()
