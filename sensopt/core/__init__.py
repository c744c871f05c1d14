"""The foundation every layer stands on: errors, safe names and escaping, parameter checks and
the one memory rule (params), files on disk (storage: atomic writes, sealed records, input
files), provenance, stage timing, the TOML reader (compat), the verdict vocabulary and its
rules, and process pools of one-thread workers. Imports nothing else of sensopt."""
