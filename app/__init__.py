"""breastnav's running system: CLI, viser app, threads, session orchestration."""
