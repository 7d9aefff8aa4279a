"""ParCo-SDF: the network, its training and evaluation (``model``), plus the torch-free geometry
(``model.geometry``) and rubber-band data engine (``model.data``) that the service shares.

Importing this package, ``model.geometry`` or ``model.data`` never imports torch.
"""

__version__ = "0.1.0"
