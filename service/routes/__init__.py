"""The HTTP routes, one module per resource; ``ROUTERS`` is what ``parco.service.app`` mounts."""

from parco.service.routes import frames, mesh, reconstruct, sdf, sessions, system

ROUTERS = [sessions.router, frames.router, mesh.router, sdf.router, reconstruct.router, system.router]

__all__ = ["ROUTERS"]
