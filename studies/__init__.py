"""Study definitions (TOML) shipped with sensopt; see ``sensopt.study.studies`` for how they are built."""
