"""ROS-free control core: models, observer, controllers, references, metrics."""
