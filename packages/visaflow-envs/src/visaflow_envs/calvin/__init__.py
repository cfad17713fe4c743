"""CALVIN-format demonstrations, the multistep evaluation protocol and the real calvin_env wrapper."""
