"""Top-down drawing of ``BusDecel-v0`` with pygame (imported lazily).

The view follows the bus: ``view_behind`` m behind its front to ``view_ahead`` m ahead, the road
drawn left to right, the sidewalks above and below with the waiting pedestrians, stop lines of
lights (coloured by their state), bus stops and the terminal, obstacles in the lane, the lead
vehicle, and a readout of time, speed and acceleration with the comfort (a_c) and safety (a_max)
limits. Works headless with ``SDL_VIDEODRIVER=dummy``.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from lexbus.bus_env.scenario import AMBER, RED

_GRASS = (96, 140, 80)
_ROAD = (70, 70, 74)
_SIDEWALK = (185, 182, 170)
_MARK = (235, 235, 235)
_BUS = (236, 190, 40)
_CAR = (60, 110, 200)
_OBJECT = (140, 90, 40)
_PERSON = (220, 40, 40)
_PEDESTRIAN = (250, 140, 30)
_LIGHT = {0: (40, 200, 60), AMBER: (250, 190, 20), RED: (230, 30, 30)}
_STOP = (30, 120, 230)
_TEXT = (255, 255, 255)
_PANEL = (20, 20, 24)


class BusRenderer:
    """Draws an env's state into an RGB array (and a window when ``human``)."""

    def __init__(self, width: int, height: int, view_behind: float, view_ahead: float,
                 human: bool = False, fps: int = 10) -> None:
        if not human:
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        import pygame

        self._pg = pygame
        # Only what drawing needs: pygame.init() would also open the audio mixer (ALSA noise on
        # headless machines).
        pygame.display.init()
        pygame.font.init()
        self.width, self.height = width, height
        self.view_behind, self.view_ahead = view_behind, view_ahead
        self.human = human
        self.fps = fps
        self.surface = pygame.Surface((width, height))
        self.window: Any = None
        self.clock: Any = None
        try:
            pygame.font.init()
            self.font: Any = pygame.font.Font(None, max(12, height // 12))
        except Exception:  # pragma: no cover - fonts unavailable
            self.font = None
        if human:
            self.window = pygame.display.set_mode((width, height))
            pygame.display.set_caption("BusDecel-v0")
            self.clock = pygame.time.Clock()

    def draw(self, env: Any) -> np.ndarray | None:
        pg = self._pg
        s = self.surface
        W, H = self.width, self.height
        dyn, world, params = env.dynamics, env.scenario, env.params
        x_bus = dyn.position
        x_lo = x_bus - self.view_behind
        scale = W / (self.view_behind + self.view_ahead)

        def px(x: float) -> int:
            return int(round((x - x_lo) * scale))

        panel = max(16, H // 5)
        road_h = H - panel
        lane_top = int(road_h * 0.35)
        lane_bot = int(road_h * 0.65)
        walk = max(4, int(road_h * 0.12))
        s.fill(_GRASS)
        pg.draw.rect(s, _SIDEWALK, (0, lane_top - walk, W, walk))
        pg.draw.rect(s, _SIDEWALK, (0, lane_bot, W, walk))
        pg.draw.rect(s, _ROAD, (0, lane_top, W, lane_bot - lane_top))
        # distance ticks every 10 m
        start = int(x_lo // 10) * 10
        for m in range(start, int(x_lo + self.view_behind + self.view_ahead) + 10, 10):
            pg.draw.line(s, _MARK, (px(m), lane_bot - 3), (px(m), lane_bot - 1))
        lane_h = lane_bot - lane_top
        mid = (lane_top + lane_bot) // 2
        # terminal
        end = px(world.route_length)
        if 0 <= end <= W:
            for k in range(0, lane_h, 6):
                c = _MARK if (k // 6) % 2 == 0 else (20, 20, 20)
                pg.draw.rect(s, c, (end, lane_top + k, 4, 6))
        # bus stops
        for stop in world.bus_stops:
            p = px(stop.position)
            if 0 <= p <= W and not (stop.served or stop.missed):
                pg.draw.line(s, _STOP, (p, lane_top), (p, lane_bot), 3)
                pg.draw.rect(s, _STOP, (p - 4, lane_bot + 1, 8, walk - 2))
        # lights
        for light in world.lights:
            p = px(light.position)
            if 0 <= p <= W:
                st, _ = light.state(env._time)
                pg.draw.line(s, _MARK, (p, lane_top), (p, lane_bot), 2)
                pg.draw.circle(s, _LIGHT[st], (p, lane_top - walk // 2), max(3, walk // 2))
        # pedestrians on the sidewalk
        r = max(3, lane_h // 8)
        for ped in world.pedestrians:
            p = px(ped.position)
            if 0 <= p <= W and ped.state in ("waiting", "walking"):
                y = lane_bot + walk // 2 if ped.state == "waiting" else lane_bot - r
                pg.draw.circle(s, _PEDESTRIAN, (p, y), r)
        # obstacles in the lane
        for o in world.obstacles:
            p = px(o.position)
            if -10 <= p <= W:
                if o.kind == "object":
                    pg.draw.rect(s, _OBJECT, (p, mid - r, 2 * r, 2 * r))
                else:
                    pg.draw.circle(s, _PERSON, (p + r, mid), r)
        lead = world.lead
        if lead is not None:
            p0, p1 = px(lead.position), px(lead.position + lead.length)
            if p1 >= 0 and p0 <= W:
                pg.draw.rect(s, _CAR, (p0, mid - lane_h // 4, max(2, p1 - p0), lane_h // 2))
        # the bus
        b0, b1 = px(x_bus - params.length), px(x_bus)
        bh = int(lane_h * 0.7)
        pg.draw.rect(s, _BUS, (b0, mid - bh // 2, max(2, b1 - b0), bh))
        pg.draw.rect(s, (30, 30, 30), (b1 - 3, mid - bh // 2, 3, bh))
        # readout: acceleration gauge with comfort/safety limits, text
        pg.draw.rect(s, _PANEL, (0, road_h, W, panel))
        amax = env.limits.max_brake_decel
        gx0, gx1 = W // 2, W - 10
        gy = road_h + panel // 2
        g_scale = (gx1 - gx0) / (2 * amax)
        g_mid = (gx0 + gx1) // 2
        pg.draw.line(s, (90, 90, 90), (gx0, gy), (gx1, gy), 2)
        for lim, col in ((params.comfort_accel, (250, 190, 20)),
                         (params.safety_accel, (230, 30, 30))):
            for sign in (-1, 1):
                gx = int(g_mid + sign * lim * g_scale)
                pg.draw.line(s, col, (gx, gy - panel // 3), (gx, gy + panel // 3), 2)
        ax = int(g_mid + max(-amax, min(amax, dyn.accel)) * g_scale)
        pg.draw.line(s, _MARK, (g_mid, gy), (ax, gy), max(3, panel // 5))
        if self.font is not None:
            text = (f"t {env._time:5.1f} s   v {dyn.speed:5.2f} m/s   "
                    f"a {dyn.accel:+5.2f} m/s2   x {x_bus:6.1f} m")
            img = self.font.render(text, True, _TEXT)
            s.blit(img, (6, road_h + (panel - img.get_height()) // 2))
        if self.human and self.window is not None:
            pg.event.pump()
            self.window.blit(s, (0, 0))
            pg.display.flip()
            self.clock.tick(self.fps)
            return None
        return np.ascontiguousarray(np.transpose(pg.surfarray.array3d(s), (1, 0, 2)))

    def close(self) -> None:
        if self.window is not None:
            self._pg.display.quit()
            self.window = None
