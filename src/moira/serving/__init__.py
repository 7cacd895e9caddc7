"""Serving regimes: how experts are held in memory and made active (see issue 4)."""
