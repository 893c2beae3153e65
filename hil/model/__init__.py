"""The drive model: what commissioning measured, as data (responses, fitted paths, baseline, lines)."""
