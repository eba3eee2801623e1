"""companion.geodesy against pymap3d (a maintained library) over the globe."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from companion.geodesy import LocalFrame


@pytest.mark.parametrize("seed", range(4))
def test_local_frame_agrees_with_pymap3d(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(250):
        lat0, lon0, alt0 = rng.uniform(-89, 89), rng.uniform(-180, 180), rng.uniform(-400, 9000)
        frame = LocalFrame(lat0, lon0, alt0)
        n, e = rng.uniform(-50_000, 50_000, 2)
        d = rng.uniform(-10_000, 1_000)
        lat, lon, alt = frame.to_geodetic(n, e, d)
        ref = [float(x) for x in pymap3d.ned2geodetic(n, e, d, lat0, lon0, alt0)]
        assert abs(lat - ref[0]) < 1e-10 and abs(lon - ref[1]) < 1e-10
        assert abs(alt - ref[2]) < 1e-6
        back = frame.to_ned(*ref)
        want = [float(x) for x in pymap3d.geodetic2ned(*ref, lat0, lon0, alt0)]
        assert np.allclose(back, want, rtol=0.0, atol=1e-6)
        assert np.allclose(back, (n, e, d), rtol=0.0, atol=1e-6)


def test_origin_maps_to_zero_and_north_is_north() -> None:
    frame = LocalFrame(47.397742, 8.545594, 488.0)
    assert np.allclose(frame.to_ned(47.397742, 8.545594, 488.0), 0.0, atol=1e-9)
    n, e, d = frame.to_ned(47.397742 + 1e-3, 8.545594, 488.0)
    assert 110.0 < n < 112.0 and abs(e) < 1e-6 and d > 0.0  # the Earth curves away: d > 0
    lat, lon, alt = frame.to_geodetic(0.0, 100.0, -10.0)
    assert lon > 8.545594 and abs(lat - 47.397742) < 1e-6 and abs(alt - 498.0) < 1e-2
