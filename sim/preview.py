"""Contact sheets: each scenario seen from a spread of poses, captioned, for people to look at."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from cropfollow.camera import Camera
from sim.field import generate_field
from sim.render import FrameEffects, Renderer
from sim.scenario import Scenario
from sim.world import pose_in_lane

# (heading φ in degrees, ratio d): centred, off to each side, turned each way.
PREVIEW_POSES = ((0.0, 0.5), (0.0, 0.3), (0.0, 0.7), (-20.0, 0.5), (20.0, 0.5), (30.0, 0.35))
PREVIEW_S_M = 12.0
TITLE_PX = 22
CAPTION_PX = 16


def contact_sheet(
    scenarios: list[Scenario], camera: Camera | None = None, look: str | None = None
) -> np.ndarray:
    """One row per scenario, one column per pose in PREVIEW_POSES; BGR uint8.

    ``look`` ("classic" or "field") overrides each scenario's ``render.look``; None keeps it.
    """
    cam = camera or Camera.default()
    rows = []
    for sc in scenarios:
        if look is not None:
            sc = with_look(sc, look)
        field = generate_field(sc)
        renderer = Renderer(field, cam)
        tiles = []
        for i, (heading, ratio) in enumerate(PREVIEW_POSES):
            frame = renderer.render(
                pose_in_lane(field, PREVIEW_S_M, ratio, heading),
                FrameEffects(noise_offset=(31 * i, 17 * i)),
            )
            caption = np.full((CAPTION_PX, cam.width, 3), 30, np.uint8)
            cv2.putText(
                caption,
                f"phi {heading:+.0f} deg  d {ratio:.2f}",
                (4, 12),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.38,
                (230, 230, 230),
                1,
                cv2.LINE_AA,
            )
            tiles.append(np.vstack([frame, caption]))
        strip = np.hstack(tiles)
        title = np.full((TITLE_PX, strip.shape[1], 3), 15, np.uint8)
        text = f"{sc.name} ({sc.render.look} look): {sc.crop.kind}, {sc.crop.growth_stage}, {sc.rows.shape} rows"
        cv2.putText(
            title, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
        rows.append(np.vstack([title, strip]))
    return np.vstack(rows)


def with_look(scenario: Scenario, look: str) -> Scenario:
    """The scenario drawn in another renderer look; refuses a look that does not exist."""
    choices = fields_choices()
    if look not in choices:
        raise ValueError(f"unknown renderer look {look!r}; use one of {', '.join(choices)}")
    return replace(scenario, render=replace(scenario.render, look=look))


def fields_choices() -> tuple[str, ...]:
    """The renderer looks a scenario's ``render.look`` may name."""
    from dataclasses import fields

    from sim.scenario import RenderSpec

    return next(f.metadata["choices"] for f in fields(RenderSpec) if f.name == "look")
