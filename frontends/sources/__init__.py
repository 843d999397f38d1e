"""Frame sources (readers). See `frontends.sources.base` for the protocol and the registry."""
