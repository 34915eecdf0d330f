"""Service request and response fields (std_srvs SetBool and Trigger)."""
from __future__ import annotations


def requested_flag(request) -> bool:
    """The `data` flag of a std_srvs/SetBool request."""
    return bool(request.data)


def answer(response, success: bool, message: str):
    """Fill a std_srvs SetBool/Trigger response; returns it for the service callback to hand back."""
    response.success = bool(success)
    response.message = str(message)
    return response
