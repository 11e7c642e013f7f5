"""The running system: session threads, shared state, frame sources, CONFIG.toml, builders, OpenIGTLink."""
