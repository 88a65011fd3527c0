"""The wastewater case study: a Contois bioreactor under learning-supported stochastic MPC.

Its plant and settings (:mod:`~bayesmpc.case_studies.wwtp.plant`), the stages of the
``bayesmpc`` command (data generation, training, evaluation, closed loop, campaigns,
calibration, the computation-time study, ``reproduce``), their figures and the case
report. Everything here is built on the generic core; nothing in the core imports it.
"""
