"""The inference side: the torch-free engine (``parco.service.engine``) and the HTTP service around it.

A request enters through ``app`` (the app factory) and a route in ``routes/``, which checks its API key
(``keys``: who it comes from, and so which sessions it may use); the route parses its body
(``bodies``), then hands the work to ``work.Work``, which admits it (``workers``), queues and locks its
``session.Session`` (kept by ``store``) and runs it on a worker thread; ``state.Service`` holds what
every request reaches, ``errors`` turns what went wrong into problem details.
"""
