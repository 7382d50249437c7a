"""aosim service packages: one package per optical-path stage."""
