"""The HTTP routes, one module per resource; ``ROUTERS`` is what ``parco.service.app`` mounts."""

from parco.service.routes import events, frames, mesh, pages, points, reconstruct, sdf, sessions, system
from parco.service.routes.deps import allow_every_method

ROUTERS = [sessions.router, frames.router, mesh.router, sdf.router, reconstruct.router, system.router]
ROUTERS += [events.router, points.router, pages.router]  # the live viewer: its events, points and pages
COMPONENTS = {**sessions.COMPONENTS}
"""Request models the routes read themselves, for the OpenAPI document's components."""
allow_every_method([route for router in ROUTERS for route in router.routes])  # 405s name every method

__all__ = ["COMPONENTS", "ROUTERS"]
