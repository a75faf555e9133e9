"""The dispatch service: route requests, haul tasks, trucks and terrain versions over a Bus."""

from dispatcher.service.dispatcher import Dispatcher

__all__ = ["Dispatcher"]
