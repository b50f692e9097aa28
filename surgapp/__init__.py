"""surgapp: a desktop and batch platform for vision-guided surgical robotics research."""

__version__ = "0.1.0"
