"""HoMeR: hybrid whole-body policies for mobile robots. This package holds the ``homer`` command
line; ``homer.clients`` (the folder ``clients/``) and ``homer.services`` (``services/``) hold the
client programs and the servers."""

__version__ = "0.3.0"
