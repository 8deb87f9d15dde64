"""Feedforward identification (paper section 3, REFERENCE section 3).

Modules: ``dataset`` (one Dataset type; array, CSV and MCAP readers), ``oe`` (continuous-time
SIMO output-error fit with a shared denominator), ``etfe`` (empirical transfer function with a
Hamming lag window), ``order`` (FIT per order and a recommendation), ``plots`` (PNG figures),
``modelfile`` (versioned JSON model file), ``experiments`` (the paper's second experiment),
``bench`` (accuracy and speed benchmark, SIPPY side by side), ``commands`` (``ecopilot identify``).
"""
