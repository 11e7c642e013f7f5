"""The paper's phantom evaluation rerun in simulation (Tables I and II) and from recordings."""
