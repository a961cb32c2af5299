"""apr_small.widgets: the static grid under every widget, the widget itself, and the fallback
without ipywidgets."""

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from apr_small import widgets as W  # noqa: E402


class Recorder:
    """A draw function that records its arguments and draws a point."""

    def __init__(self, title=""):
        self.calls, self.title = [], title

    def __call__(self, ax, **setting):
        self.calls.append((setting, ax))
        for a in ax if isinstance(ax, list) else [ax]:
            a.plot([0, 1], [0, setting.get("a", 0)])
        if self.title:
            (ax[0] if isinstance(ax, list) else ax).set_title(self.title)


SETTINGS = [{"a": 1, "mode": "x"}, {"a": 2, "mode": "y"}, {"a": 3.5, "mode": "x"}]


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close("all")


def test_grid_calls_draw_once_per_setting_and_titles_each_panel():
    draw = Recorder(title="own title")
    fig = W.grid(draw, SETTINGS, ncols=2)
    assert [s for s, _ in draw.calls] == SETTINGS
    axes = [ax for _, ax in draw.calls]
    assert len(set(map(id, axes))) == len(SETTINGS) and all(ax.figure is fig for ax in axes)
    assert [ax.get_title() for ax in axes] == ["a = 1, mode = x\nown title", "a = 2, mode = y\nown title",
                                               "a = 3.5, mode = x\nown title"]
    assert len(fig.axes) == 4 and not fig.axes[3].axison  # 2 x 2, the unused panel switched off


def test_grid_gives_each_setting_its_panels_and_projection():
    draw = Recorder()
    fig = W.grid(draw, SETTINGS[:2], panels=2, projection="3d")
    assert len(fig.axes) == 4
    for setting, ax in draw.calls:
        assert isinstance(ax, list) and len(ax) == 2 and all(hasattr(a, "zaxis") for a in ax)
        assert ax[0].get_title() == W.setting_label(setting)
    with pytest.raises(ValueError):
        W.grid(draw, [])


def test_the_widget_redraws_with_its_controls():
    pytest.importorskip("ipywidgets")
    draw = Recorder()
    w = W.make_widget(draw, {"a": (0, 5, 1, 2), "b": (0.0, 1.0, 0.1, 0.5), "mode": ["x", "y"]})
    assert draw.calls[-1][0] == {"a": 2, "b": 0.5, "mode": "x"}  # drawn once at the initial values
    a, b, mode = w.kwargs_widgets
    assert type(a).__name__ == "IntSlider" and type(b).__name__ == "FloatSlider"
    assert type(mode).__name__ == "Dropdown"
    a.value, mode.value = 4, "y"  # each change redraws
    w.update()
    assert draw.calls[-1][0] == {"a": 4, "b": 0.5, "mode": "y"}
    assert draw.calls[-1][1].get_title() == "a = 4, b = 0.5, mode = y"


def test_a_widget_whose_first_draw_fails_raises():
    pytest.importorskip("ipywidgets")

    def broken(ax, a):
        raise RuntimeError("bad draw")

    with pytest.raises(RuntimeError, match="bad draw"):
        W.make_widget(broken, {"a": (0, 5, 1, 2)})


def test_without_ipywidgets_explore_still_draws_the_grid(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ipywidgets", None)  # import ipywidgets -> ImportError
    monkeypatch.setattr(W, "_in_kernel", lambda: True)
    shown = []
    monkeypatch.setattr(plt, "show", lambda *a, **k: shown.append(plt.gcf()))
    draw = Recorder()
    W.explore(draw, {"a": (0, 5, 1, 2), "mode": ["x", "y"]}, SETTINGS)
    assert [s for s, _ in draw.calls] == SETTINGS
    assert len(shown) == 1 and len(shown[0].axes) == len(SETTINGS)
    out = capsys.readouterr().out.strip().splitlines()
    assert out == [W.NO_WIDGETS]
    with pytest.raises(ImportError):
        W.make_widget(draw, {"a": (0, 5, 1, 2)})


def test_importing_the_module_loads_no_widget_or_notebook_code():
    import subprocess

    code = ("import sys, apr_small.widgets\n"
            "print(sorted(m for m in ('ipywidgets', 'IPython', 'ipykernel') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
