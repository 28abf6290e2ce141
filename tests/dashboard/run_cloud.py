"""`machdr-cloud run -c CLOUD_TOML` with the dashboard component added, for the tests to use
until cloud/service.py registers it (then the tests run `machdr-cloud run` itself)."""

import sys

from machdr.cloud import config, service
from machdr.cloud.dashboard.component import DashboardComponent
from machdr.shared.daemon import setup_logging


def main(path: str) -> int:
    cfg = config.load(path)
    setup_logging(cfg.cloud.log_level)
    daemon, parts = service.build(cfg)
    if not any(isinstance(c, DashboardComponent) for c in daemon.components):
        daemon.components.append(DashboardComponent(cfg, parts["store"], parts["zenoh"]))
    return daemon.run()


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
