"""Certification: the options record, one case through the chain (bounds, criterion, witness
replay, branch and bound, verdict), a study of cases in process, in a pool or on a Dask
cluster, resume, and re-deriving a saved certificate (sensopt verify)."""
