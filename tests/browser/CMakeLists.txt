# Browser tests (filled in by the dashboard work).
