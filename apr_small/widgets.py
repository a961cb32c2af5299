"""A widget in a running notebook, and the same plot at fixed settings for the static book.

The HTML book is built without the widgets' JavaScript (``nb_ipywidgets_js: {}`` in
``_config.yml``, so that it reads offline): a widget there is an empty box. :func:`explore`
therefore always draws, under the widget, one figure of the widget's plot at a few fixed
settings, made by the same function.

Example (a chapter cell)::

    def draw_wave(freq, phase, ax):
        x = np.linspace(0, 1, 200)
        ax.plot(x, np.sin(2 * np.pi * freq * x + phase))

    explore(draw_wave, {"freq": (1, 5, 1, 2), "phase": (0.0, 3.0, 0.1, 0.0)},
            [{"freq": 1, "phase": 0.0}, {"freq": 3, "phase": 1.5}])

``draw(**setting, ax=...)`` draws into a matplotlib axes (a list of ``panels`` axes when
``panels > 1``); it may set a title, which is shown under the setting. ipywidgets and
IPython are imported inside the functions, so importing this module loads neither.
"""

from __future__ import annotations

import math
from typing import Callable, Mapping, Sequence

__all__ = ["explore", "grid", "make_widget", "setting_label"]

NO_WIDGETS = "ipywidgets is not installed: the figure below shows the widget's plot at fixed settings"


def setting_label(setting: Mapping) -> str:
    """``{"beta": 10.0, "mode": "random"}`` -> ``"beta = 10, mode = random"``."""
    return ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in setting.items())


def _axes(fig, nrows: int, ncols: int, projection: str | None):
    kw = {"projection": projection} if projection else {}
    return [[fig.add_subplot(nrows, ncols, r * ncols + c + 1, **kw) for c in range(ncols)] for r in range(nrows)]


def _draw_titled(draw: Callable, setting: Mapping, group: list) -> None:
    draw(**setting, ax=group[0] if len(group) == 1 else group)
    own = group[0].get_title()
    group[0].set_title(setting_label(setting) + (f"\n{own}" if own else ""), fontsize=8)


def grid(draw: Callable, settings: Sequence[Mapping], *, ncols: int = 4, panels: int = 1,
         panel_size: tuple[float, float] = (2.6, 2.6), projection: str | None = None):
    """One figure of ``draw`` at each of ``settings``: ``ncols`` settings per row, each given
    ``panels`` adjacent axes (of ``projection``, e.g. ``"3d"``) and titled with its setting.
    Returns the figure (not shown)."""
    import matplotlib.pyplot as plt

    if not settings:
        raise ValueError("grid needs at least one setting")
    ncols = max(1, min(ncols, len(settings)))
    nrows = math.ceil(len(settings) / ncols)
    fig = plt.figure(figsize=(panel_size[0] * ncols * panels, panel_size[1] * nrows))
    axes = _axes(fig, nrows, ncols * panels, projection)
    for k in range(nrows * ncols):
        r, c = divmod(k, ncols)
        group = axes[r][c * panels:(c + 1) * panels]
        if k < len(settings):
            _draw_titled(draw, settings[k], group)
        else:
            for ax in group:
                ax.set_axis_off()
    fig.tight_layout()
    return fig


def _control(widgets, name: str, spec):
    """A slider for ``(min, max, step, value)`` (integer if all four are), a drop-down for a list."""
    if isinstance(spec, list):
        return widgets.Dropdown(options=spec, value=spec[0], description=name)
    lo, hi, step, value = spec
    kind = widgets.IntSlider if all(isinstance(v, int) for v in spec) else widgets.FloatSlider
    return kind(min=lo, max=hi, step=step, value=value, description=name, continuous_update=False)


def make_widget(draw: Callable, sliders: Mapping[str, tuple | list], *, panels: int = 1,
                panel_size: tuple[float, float] = (2.6, 2.6), projection: str | None = None):
    """The ``ipywidgets.interactive`` object (not displayed) that redraws ``draw`` on every
    change; ``sliders`` maps each argument to ``(min, max, step, value)`` or a list of options.
    It draws once at the initial values, and an error there is raised (not only logged).
    Raises ``ImportError`` without ipywidgets."""
    import ipywidgets as widgets
    import matplotlib.pyplot as plt

    errors = []

    def update(**setting):
        try:
            fig = plt.figure(figsize=(panel_size[0] * panels * 1.3, panel_size[1] * 1.3))
            _draw_titled(draw, setting, _axes(fig, 1, panels, projection)[0])
            fig.tight_layout()
            plt.show()
        except Exception as err:  # ipywidgets only logs it: keep it to re-raise below
            errors.append(err)
            raise

    widget = widgets.interactive(update, **{k: _control(widgets, k, v) for k, v in sliders.items()})
    if errors:  # the first draw, at the initial values, failed: fail loudly, not in the widget's box
        raise errors[0]
    return widget


def _in_kernel() -> bool:
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and hasattr(shell, "kernel")


def explore(draw: Callable, sliders: Mapping[str, tuple | list], settings: Sequence[Mapping], *,
            ncols: int = 4, panels: int = 1, panel_size: tuple[float, float] = (2.6, 2.6),
            projection: str | None = None) -> None:
    """Show a widget of ``draw`` (in a running kernel with ipywidgets), then always the
    static :func:`grid` of ``draw`` at ``settings``, for the HTML book.

    ``sliders``: ``{argument: (min, max, step, value)}`` (integer sliders when all four are
    ints) or ``{argument: [option, ...]}`` (a drop-down). ``draw(**setting, ax=...)``.
    Without ipywidgets one line says so and only the grid is drawn.
    """
    import matplotlib.pyplot as plt

    if _in_kernel():
        try:
            widget = make_widget(draw, sliders, panels=panels, panel_size=panel_size, projection=projection)
        except ImportError:
            print(NO_WIDGETS)
        else:
            from IPython.display import display

            display(widget)
    else:
        try:
            import ipywidgets  # noqa: F401
        except ImportError:
            print(NO_WIDGETS)
    grid(draw, settings, ncols=ncols, panels=panels, panel_size=panel_size, projection=projection)
    plt.show()
