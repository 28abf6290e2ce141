"""`machdr-agent run`: the long-running agent beside the machine, as components on one loop.

Built here from: the shared state (``state.py``: Zenoh link, driver owner, audit log, spool) ·
the driver's one owner (``owner.py``) · recovery, audit outbox, presence, uploads, schedule
(``components.py``) · monitoring (``monitoring.py``) · recommendations (verify → check → policy
→ apply → verify, ``recommendations.py``) · the control socket and remote queryables for the CLI
and the dashboard (``handlers.py``).
"""

from __future__ import annotations

import logging

from machdr.shared import machine as machines
from machdr.shared import zconf
from machdr.shared.daemon import Daemon
from machdr.shared.errors import ConfigError

from .components import AuditComponent, Presence, Recovery, Schedule, Uploads
from .config import AgentConfig
from .control import ControlServer, socket_path
from .handlers import Control, RemoteRequests
from .monitoring import Monitor
from .recommendations import Recommendations
from .state import Agent

__all__ = ["Agent", "build"]
log = logging.getLogger("machdr.agent")


def build(cfg: AgentConfig, machine_spec: str | None = None, driver: str | None = None):
    """The daemon and its agent state (returned for tests)."""
    m = machines.load(machine_spec or cfg.machine_spec())
    if not cfg.zenoh.connect and not cfg.zenoh.role_file:
        raise ConfigError("the agent daemon needs a Zenoh endpoint",
                          hint="set [zenoh] connect in agent.toml or pass --connect")
    agent = Agent(cfg, m, driver or cfg.agent.driver)
    if not cfg.security.require_signature and (far := zconf.off_host(agent.z.config)):
        log.warning("INSECURE machdr-agent: recommendations are accepted unsigned over %s; set "
                    "[security] require_signature = true with the cloud's public_keys "
                    "(docs/security.md)", ", ".join(far))
    presence = Presence(agent)
    uploads = Uploads(agent)
    recs = Recommendations(agent, presence)
    handlers = Control(agent, recs, uploads, presence).handlers()
    control = ControlServer(socket_path(agent.state_dir), handlers)
    comps = [agent.z, agent.drv, Recovery(agent), AuditComponent(agent), presence, Monitor(agent),
             uploads, recs, control, RemoteRequests(agent, handlers)]
    if cfg.daemon.capture_every_s > 0:
        comps.append(Schedule(agent, control))
    return Daemon("machdr-agent", comps), agent
