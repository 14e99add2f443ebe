"""insar_metrology: baseline metrology simulation and onboard baseline estimator for dual-antenna InSAR."""

__version__ = '0.1.0'
