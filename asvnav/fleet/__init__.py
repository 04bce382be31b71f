"""Fleet operations: `asvnav fleet ...` (keys: asvnav.fleet.keys)."""
