"""netem process shell: the Zenoh relay applying shared.channel per direction (see relay.py)."""
