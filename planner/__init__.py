"""Package placeholder; see DESIGN section 2."""
