"""The inference side: the torch-free engine (``service.engine``) and the HTTP service around it."""
