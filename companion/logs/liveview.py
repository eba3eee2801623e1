"""The live view: the tick record served over the Foxglove WebSocket protocol (foxglove-sdk).

Off by default (`[liveview] enabled`). A task of the daemon publishes the newest tick
record at `rate_hz`, outside the control tick (the SDK's server runs in its own threads;
publishing only queues), on three channels:

* `/companion/scene` (foxglove.SceneUpdate): the own vehicle with its protection sphere
  (radius r_min), each neighbor's estimate with its uncertainty region (`uncertainty_shape`:
  the ball of radius b_i, or the upright cylinder of radius b_i − b_v and half-height b_i
  when b_v of it is vertical only, a pressure altitude's offset), red while its barrier row
  binds, amber when h_i < r_min, else blue;
* `/companion/tick` (JSON, schema `companion.Tick`): the whole record, for Plot panels
  (`/companion/tick.u_cmd_ned_mps[0]`, `/companion/tick.neighbors[:]{id=="icao:…"}.h`);
* `/companion/status` (JSON): action, QP status, commanding and why not, threat.

Frames: the scene is in frame `local_enu`, the autopilot's local frame with Foxglove's
axes (x east, y north, z up: x = e, y = n, z = −d of NED), so the 3D panel shows north up.
`configs/foxglove-layout.json` opens the 3D panel and the plots.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from companion.config import LiveViewConfig
from companion.errors import LiveViewError
from companion.logs.record import TICK_SCHEMA, NeighborRecord, TickRecord

FRAME = "local_enu"
_MIN_SIZE_M = 0.2  # the smallest drawn diameter of a region


def uncertainty_shape(bound_m: float, vertical_m: float) -> tuple[str, float, float]:
    """(shape, horizontal diameter m, height m) of the region an estimate's error lies in
    (barrier.barrier_rows): the ball ‖e‖ ≤ b, or, when b_v > 0 of b is vertical only, the
    upright cylinder ‖e_h‖ ≤ b − b_v, |e_z| ≤ b."""
    b = max(bound_m, 0.0)
    if not vertical_m > 0.0:  # none, or not a number: the ball
        d = max(2.0 * b, _MIN_SIZE_M)
        return "sphere", d, d
    return "cylinder", max(2.0 * (b - vertical_m), _MIN_SIZE_M), max(2.0 * b, _MIN_SIZE_M)


_STATUS_SCHEMA = {
    "title": "companion.Status",
    "type": "object",
    "properties": {
        "t_s": {"type": "number"},
        "action": {"type": "string"},
        "qp_status": {"type": "string"},
        "commanding": {"type": "boolean"},
        "not_ready": {"type": "string"},
        "threat": {"type": ["object", "null"]},
    },
}


_STATUS_KEYS = ("t_s", "action", "qp_status", "commanding", "not_ready", "threat")


def enu(p_ned_m: list[float]) -> tuple[float, float, float]:
    """A local NED point in Foxglove's z-up frame: (east, north, up)."""
    return float(p_ned_m[1]), float(p_ned_m[0]), -float(p_ned_m[2])


class LiveView:
    """A Foxglove WebSocket server and its channels; `publish(record)` sends one tick."""

    def __init__(self, cfg: LiveViewConfig, r_min_m: float, logger: logging.Logger) -> None:
        try:
            import foxglove
            from foxglove.channels import SceneUpdateChannel
        except ImportError as exc:
            raise LiveViewError(
                "liveview.enabled needs the foxglove-sdk package: pip install '.[liveview]'"
            ) from exc
        self._fg = foxglove
        self._log = logger
        self.r_min_m = r_min_m
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="drone-safety-companion", host=cfg.host, port=cfg.port, context=self._ctx
            )
        except RuntimeError as exc:
            raise LiveViewError(f"live view on {cfg.host}:{cfg.port}: {exc}") from exc
        self.scene = SceneUpdateChannel("/companion/scene", context=self._ctx)
        self.tick = foxglove.Channel(
            "/companion/tick", schema=TICK_SCHEMA, message_encoding="json", context=self._ctx
        )
        self.status = foxglove.Channel(
            "/companion/status", schema=_STATUS_SCHEMA, message_encoding="json", context=self._ctx
        )
        self.published = 0
        self.errors = 0
        logger.info("live view: foxglove WebSocket on ws://%s:%d", cfg.host, self.server.port)

    @property
    def port(self) -> int:
        return int(self.server.port)

    def _placed(self, p_ned_m: list[float], rgba: tuple[float, ...]) -> dict[str, Any]:
        """The pose (upright, at p) and colour of a primitive."""
        m = self._fg.messages
        x, y, z = enu(p_ned_m)
        return {
            "pose": m.Pose(position=m.Vector3(x=x, y=y, z=z), orientation=m.Quaternion(w=1.0)),
            "color": m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
        }

    def _sphere(self, p_ned_m: list[float], radius_m: float, rgba: tuple[float, ...]) -> Any:
        m = self._fg.messages
        d = max(2.0 * radius_m, _MIN_SIZE_M)
        return m.SpherePrimitive(size=m.Vector3(x=d, y=d, z=d), **self._placed(p_ned_m, rgba))

    def _neighbor(self, nb: NeighborRecord, rgba: tuple[float, ...]) -> Any:
        """A neighbor's entity: its estimate (a dot) and its uncertainty region."""
        m = self._fg.messages
        p = nb["p_est_ned_m"]
        shape, diameter_m, height_m = uncertainty_shape(
            float(nb["bound_m"]), float(nb.get("bound_vertical_m") or 0.0)
        )
        spheres = [self._sphere(p, 0.5, (*rgba[:3], 1.0))]
        cylinders = []
        if shape == "sphere":
            spheres.append(self._sphere(p, 0.5 * diameter_m, rgba))
        else:
            cylinders.append(
                m.CylinderPrimitive(
                    size=m.Vector3(x=diameter_m, y=diameter_m, z=height_m),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    **self._placed(p, rgba),
                )
            )
        return m.SceneEntity(frame_id=FRAME, id=str(nb["id"]), spheres=spheres, cylinders=cylinders)

    def publish(self, record: TickRecord, t_unix_ns: int) -> None:
        """Send one tick record on every channel; errors are counted, never raised."""
        m = self._fg.messages
        try:
            entities = []
            own = record["own_p_ned_m"]
            if own is not None:
                entities.append(
                    m.SceneEntity(
                        frame_id=FRAME,
                        id="own",
                        spheres=[
                            self._sphere(own, 0.5, (0.1, 0.8, 0.1, 1.0)),
                            self._sphere(own, self.r_min_m, (0.1, 0.8, 0.1, 0.15)),
                        ],
                    )
                )
            for nb in record["neighbors"]:
                h = nb["h"]
                if nb["active"]:
                    rgba = (0.9, 0.1, 0.1, 0.35)
                elif h is not None and h < self.r_min_m:
                    rgba = (1.0, 0.6, 0.0, 0.3)
                else:
                    rgba = (0.2, 0.4, 1.0, 0.25)
                entities.append(self._neighbor(nb, rgba))
            self.scene.log(m.SceneUpdate(entities=entities), log_time=t_unix_ns)
            self.tick.log(json.dumps(record).encode(), log_time=t_unix_ns)
            status = {k: record.get(k) for k in _STATUS_KEYS}
            self.status.log(json.dumps(status).encode(), log_time=t_unix_ns)
            self.published += 1
        except (RuntimeError, ValueError, TypeError) as exc:
            self.errors += 1
            if self.errors == 1:
                self._log.warning("live view: cannot publish a tick: %s", exc)

    def close(self) -> None:
        self.server.stop()
