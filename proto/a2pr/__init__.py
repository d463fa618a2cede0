"""a2pr's protobuf packages."""
