"""Presentation of a run's results: the HTML report (:mod:`.html`) and the run summary
printed by ``graspforge run`` (:mod:`.summary`). Both read committed datasets by name; the
engine (:mod:`graspforge.pipeline`) knows no dataset or stage by name.
"""
