"""Study definitions (TOML) shipped with sensopt; see ``sensopt.study`` for how they are built."""
