"""The configs shipped with fedhub (package data `fedhub.configs`; see fedhub.config.resolve)."""
