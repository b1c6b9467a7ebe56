"""Scene presets: the ranges a generated scene is drawn from.

``paper`` resembles the reference cell (``../shared/real/paper_scene_1``): a D455 about 790 mm above a white
board, a glossy blue bin, black highlighters with yellow caps. ``random`` widens every range (camera model,
height, tilt, colours, lights, clutter) for transfer to cells that look different.
"""

from __future__ import annotations

from dataclasses import dataclass

Range = tuple[float, float]
Color = tuple[float, float, float]
"""Linear BGR reflectance in [0, 1]."""

PAPER_OBJECT_HEIGHTS_MM = (19.0, 55.0, 65.0, 83.0, 139.0)
"""The heights of the objects above the table in the paper's experiments (Table 3)."""


@dataclass(frozen=True)
class Preset:
    """Ranges for every random choice of the generator."""

    name: str
    fx: Range = (376.0, 383.0)
    """Focal length in px at 640×480 (D455 colour ≈ 379.5, OAK-D ≈ 450–500)."""
    principal_jitter_px: float = 3.0
    camera_height_mm: Range = (780.0, 805.0)
    camera_tilt_deg: Range = (0.0, 1.5)
    camera_yaw_deg: Range = (-1.5, 1.5)
    camera_offset_mm: float = 20.0
    baseline_mm: Range = (95.0, 95.0)
    disparity_noise_px: Range = (0.05, 0.08)
    object_heights_mm: tuple[float, ...] = PAPER_OBJECT_HEIGHTS_MM
    discrete_height_share: float = 0.6
    """Share of scenes whose pens sit at one of ``object_heights_mm``; the rest anywhere in between."""
    floor_tilt_deg: Range = (0.0, 2.0)
    bin_floor_mm: tuple[Range, Range] = ((300.0, 350.0), (210.0, 250.0))
    bin_wall_height_mm: Range = (110.0, 140.0)
    bin_wall_flare_deg: Range = (6.0, 12.0)
    bin_yaw_deg: Range = (-45.0, 45.0)
    bin_colors: tuple[Color, ...] = ((0.45, 0.16, 0.02), (0.55, 0.22, 0.03), (0.40, 0.12, 0.01))
    bin_specular: Range = (0.25, 0.6)
    pen_count: tuple[int, int] = (1, 8)
    pen_length_mm: Range = (125.0, 135.0)
    pen_half_width_mm: Range = (12.5, 14.5)
    pen_half_height_mm: Range = (6.5, 8.0)
    pen_body_colors: tuple[Color, ...] = ((0.02, 0.02, 0.02), (0.03, 0.03, 0.035))
    pen_cap_colors: tuple[Color, ...] = ((0.05, 0.75, 0.70), (0.08, 0.80, 0.65))
    neighbour_share: float = 0.35
    """Share of pens placed next to or across an earlier pen (touching, crossing)."""
    board_color: Range = (0.62, 0.75)
    board_size_mm: tuple[Range, Range] = ((860.0, 900.0), (660.0, 700.0))
    background_colors: tuple[Color, ...] = ((0.05, 0.05, 0.05), (0.10, 0.10, 0.09), (0.03, 0.04, 0.05))
    light_offset_mm: float = 600.0
    light_height_mm: Range = (1400.0, 1800.0)
    light_intensity: Range = (0.85, 1.1)
    ambient: Range = (0.30, 0.40)
    white_balance_jitter: float = 0.06
    exposure: Range = (0.9, 1.15)
    blur_sigma_px: Range = (0.5, 0.9)
    noise_sigma: Range = (1.0, 2.5)
    distractors: tuple[int, int] = (0, 0)


PRESETS: dict[str, Preset] = {
    "paper": Preset(name="paper"),
    "random": Preset(
        name="random",
        fx=(370.0, 500.0),
        principal_jitter_px=8.0,
        camera_height_mm=(700.0, 900.0),
        camera_tilt_deg=(0.0, 6.0),
        camera_yaw_deg=(-6.0, 6.0),
        camera_offset_mm=40.0,
        baseline_mm=(75.0, 95.0),
        disparity_noise_px=(0.05, 0.1),
        discrete_height_share=0.4,
        floor_tilt_deg=(0.0, 4.0),
        bin_floor_mm=((260.0, 350.0), (190.0, 260.0)),
        bin_wall_height_mm=(70.0, 150.0),
        bin_wall_flare_deg=(3.0, 15.0),
        bin_yaw_deg=(-90.0, 90.0),
        bin_colors=((0.45, 0.16, 0.02), (0.05, 0.30, 0.05), (0.05, 0.05, 0.45), (0.2, 0.2, 0.2),
                    (0.5, 0.5, 0.5), (0.05, 0.2, 0.5), (0.08, 0.08, 0.08), (0.6, 0.55, 0.45)),
        bin_specular=(0.05, 0.7),
        pen_count=(0, 12),
        pen_length_mm=(115.0, 145.0),
        pen_half_width_mm=(11.0, 15.5),
        pen_half_height_mm=(6.0, 8.5),
        pen_body_colors=((0.02, 0.02, 0.02), (0.05, 0.75, 0.70), (0.45, 0.05, 0.75), (0.05, 0.45, 0.85),
                         (0.70, 0.35, 0.05), (0.05, 0.55, 0.10), (0.75, 0.75, 0.75), (0.5, 0.05, 0.05)),
        pen_cap_colors=((0.05, 0.75, 0.70), (0.45, 0.05, 0.75), (0.05, 0.45, 0.85), (0.70, 0.35, 0.05),
                        (0.05, 0.55, 0.10), (0.02, 0.02, 0.02), (0.8, 0.8, 0.8)),
        neighbour_share=0.3,
        board_color=(0.45, 0.85),
        background_colors=((0.05, 0.05, 0.05), (0.2, 0.25, 0.3), (0.1, 0.2, 0.3), (0.3, 0.3, 0.3)),
        light_offset_mm=900.0,
        light_height_mm=(1000.0, 2200.0),
        light_intensity=(0.6, 1.3),
        ambient=(0.15, 0.5),
        white_balance_jitter=0.15,
        exposure=(0.7, 1.3),
        blur_sigma_px=(0.3, 1.0),
        noise_sigma=(0.8, 4.0),
        distractors=(0, 3),
    ),
}
