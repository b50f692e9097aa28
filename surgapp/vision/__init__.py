"""The core vision toolkit every camera plugin uses: boards, marker and board detection, PnP, calibrations,
pose errors.  One home for each, so no plugin re-writes them."""
