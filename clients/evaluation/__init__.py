"""Evaluation in the simulator: ``homer eval``'s config (:mod:`.config`), one roll-out
(:mod:`.episode`), the agent prepared from checkpoints or services (:mod:`.runner`), salient-point
sources (:mod:`.salient`), results and their summary (:mod:`.results`), and where the episodes run:
worker processes (:mod:`.workers`) or a Ray cluster (:mod:`.on_ray`). The command itself is
:mod:`homer.clients.evaluate`.
"""
