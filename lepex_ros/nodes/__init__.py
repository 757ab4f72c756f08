"""One module per executable; each node only converts messages, calls lepex_ros.core and publishes."""
