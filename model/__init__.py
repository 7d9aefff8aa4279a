"""ParCo-SDF: the network, its training and evaluation (``model``), plus the torch-free geometry
(``parco.core``) and rubber-band data engine (``parco.model.data``) that the service shares.

Importing this package, ``parco.core`` or ``parco.model.data`` never imports torch.
"""

__version__ = "0.1.0"
