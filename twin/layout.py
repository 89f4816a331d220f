"""A Foxglove layout for a twin's channels: the 3D scene, position errors, voltages and the log.

Written with the Foxglove SDK's layout types, so the file is what Foxglove itself expects. Array
fields are expanded per index, so one layout serves every array size and wire count; the camera
looks down on the chip of the scenario it is made for. The repository keeps the layout of the
default scenario (``foxglove/nanowire-twin.json``); ``twin layout`` writes others.
"""

from __future__ import annotations

import foxglove.layouts as fl

from nanowire_core.bus import Keys
from twin.scene import FRAME, MM_PER_UM


def foxglove_layout(scenario, twin_id: str = "twin0") -> str:
    """The layout as JSON text."""
    keys = Keys(twin_id)
    d = scenario.device
    x0, x1, y0, y1 = d.bounds_um()
    span_mm = max(x1 - x0, y1 - y0) * MM_PER_UM
    centre = ((x0 + x1) / 2 * MM_PER_UM, (y0 + y1) / 2 * MM_PER_UM, 0.0)
    scene = fl.ThreeDeePanel(
        title="chip",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME,
            fixed_frame=FRAME,
            follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=2.2 * span_mm, target_offset=centre,
                                                phi=0.0, theta_offset=0.0, near=1e-4, far=100.0),  # fmt: skip
            topics={keys.scene: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
            layers={"grid": fl.BaseRendererGridLayerSettings(frame_id=FRAME, size=round(2 * span_mm, 3),
                                                             divisions=20, position=centre, visible=True)},  # fmt: skip
            scene=fl.BaseRendererSceneSettings(background_color="#ffffff"),
        ),
    )
    errors = fl.PlotPanel(
        title="distance to target (um)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{keys.errors}.error_um", label="wire", array_expansion="byIndex"),
                   fl.PlotSeries(value=f"{keys.errors}.tolerance_um", label="tolerance", line_style="dashed",
                                 color="#888888")],  # fmt: skip
            y_axis_label="um", min_y_value=0, show_legend=True, legend_display="top",
        ),
    )
    voltages = fl.PlotPanel(
        title="electrode voltages (V)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{keys.command}.u_V", label="electrode", array_expansion="byIndex",
                                 line_interpolation="step")],  # fmt: skip
            y_axis_label="V", min_y_value=-d.u_bound_V, max_y_value=d.u_bound_V, show_legend=True,
            legend_display="top",
        ),
    )
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=keys.log, show_level=True))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=errors),
        fl.SplitItem(proportion=2, content=voltages),
        fl.SplitItem(proportion=1, content=log),
    ])  # fmt: skip
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=2, content=right)]))  # fmt: skip
    return layout.to_json()
