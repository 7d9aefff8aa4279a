"""The inference side: the torch-free engine (``parco.service.engine``) and the HTTP service around it."""
