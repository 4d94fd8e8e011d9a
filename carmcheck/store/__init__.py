"""Stage 6, the registry: the only package that talks to the database (:mod:`carmcheck.store.registry`).
"""
