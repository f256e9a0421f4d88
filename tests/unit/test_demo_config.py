"""The demo's standalone cell config: the bus for each way of running the drives, and what it widens."""

from __future__ import annotations

from cellgate.demo.cell import demo_config
from gateway.canbus import MULTICAST_GROUP
from gateway.config import load_config


def test_demo_config_bus_follows_where_the_drives_run(tmp_path):
    base = load_config()
    inside = load_config(demo_config(base, tmp_path / "a", drives_process=False))
    apart = load_config(demo_config(base, tmp_path / "b", drives_process=True))
    assert inside.can.interface == "virtual" and inside.can.channel.startswith("demo-")
    assert (apart.can.interface, apart.can.channel) == ("udp_multicast", MULTICAST_GROUP)
    for cfg in (inside, apart):
        assert cfg.zenoh.endpoint.startswith("tcp/127.0.0.1:") and cfg.zenoh.endpoint != base.zenoh.endpoint
        assert cfg.gateway.record_dir.startswith(str(tmp_path))
        for name, axis in cfg.axes.items():
            assert axis.following_error_window == 3 * base.axes[name].following_error_window
        assert cfg.drives.sync_loss_periods >= 50 and cfg.gateway.feedback_loss_cycles >= 50


def test_demo_error_options_default_to_the_plant_calibration_error():
    import argparse

    from cellgate.demo import error_args, error_of
    from cellgate.demo.plant import CalibrationError

    p = argparse.ArgumentParser()
    error_args(p)
    assert error_of(p.parse_args([])) == CalibrationError()
