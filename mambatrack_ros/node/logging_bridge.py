"""Route the library's Python ``logging`` into the node's ROS logger (console, /rosout and log files)."""
from __future__ import annotations

import logging

LIBRARY_LOGGERS = ("mambatrack_ros", "msg_adapters")


class RosLogHandler(logging.Handler):
    def __init__(self, ros_logger) -> None:
        super().__init__()
        self._ros = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = f"[{record.name}] {record.getMessage()}"
            if record.exc_info:
                text += "\n" + logging.Formatter().formatException(record.exc_info)
            if record.levelno >= logging.ERROR:
                self._ros.error(text)
            elif record.levelno >= logging.WARNING:
                self._ros.warning(text)
            elif record.levelno >= logging.INFO:
                self._ros.info(text)
            else:
                self._ros.debug(text)
        except Exception:
            self.handleError(record)


def route_to_ros(ros_logger, level: int = logging.INFO) -> list[tuple[logging.Logger, RosLogHandler]]:
    """Attach a handler to each library logger; returns what ``unroute`` needs to undo it."""
    routes = []
    for name in LIBRARY_LOGGERS:
        logger = logging.getLogger(name)
        handler = RosLogHandler(ros_logger)
        logger.addHandler(handler)
        logger.setLevel(level)
        logger.propagate = False  # one copy of each line, in the ROS format
        routes.append((logger, handler))
    return routes


def unroute(routes: list[tuple[logging.Logger, RosLogHandler]]) -> None:
    for logger, handler in routes:
        logger.removeHandler(handler)
        logger.propagate = True
