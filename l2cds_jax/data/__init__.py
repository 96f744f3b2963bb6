"""The data: the collection protocol (light: the CLI's parsers read its constants before JAX
loads), batched collection, and the transition datasets' file format."""
