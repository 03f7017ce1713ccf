"""The Python API: load a trained network, fly it in the closed loop, read the certificates.

::

    import towkite

    network = towkite.load_controller("results/models/nn_eta_d2")
    runs = towkite.fly(network, config="config/smoke.yaml", draw_set="test", runs=2, duration=3.0)
    certificate = towkite.read_certificate("results/verification/guarantee.json", "host")

:func:`load_controller` (:mod:`towkite.api.controller`), :func:`fly` (:mod:`towkite.api.flight`: a host network
campaign of one shard, the pipeline's closed loop) and :func:`read_certificate` (:mod:`towkite.api.certificate`).
The top layer of the package: it imports the layers below it and nothing imports it (pyproject.toml,
``[tool.importlinter]``).
"""

from towkite.api.certificate import Certificate, read_certificate, read_certificates
from towkite.api.controller import Controller, load_controller
from towkite.api.flight import fly

__all__ = ["Certificate", "Controller", "fly", "load_controller", "read_certificate", "read_certificates"]
