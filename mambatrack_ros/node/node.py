"""The live ROS 2 node (plain or managed): the executor serves ROS traffic, one worker thread runs
enhancer and tracker.

The image callback only drops the message into a one-slot mailbox (newest wins, overwrites counted as
drops), so the executor never waits for the network and the result always belongs to a recent frame.
Prompts, ROIs and resets go through the same mailbox, so the worker applies them in arrival order.
"""
from __future__ import annotations

import array
import difflib
import threading
import time
import traceback
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.srv import ChangeState
from rcl_interfaces.msg import SetParametersResult
from rclpy._rclpy_pybind11 import RCLError
from rclpy.clock import Clock, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.service import Service
from sensor_msgs.msg import CompressedImage, Image, RegionOfInterest
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from vision_msgs.msg import Detection2DArray

from mambatrack_ros.log_throttle import LogThrottle
from mambatrack_ros.node.logging_bridge import route_to_ros, unroute
from mambatrack_ros.node.mailbox import Mailbox, Work
from mambatrack_ros.node.params import PARAMETERS, NodeSettings, descriptor, settings_from_values
from mambatrack_ros.node.qos import (
    COMMAND_QOS,
    DETECTIONS_QOS,
    DIAGNOSTICS_QOS,
    IMAGE_OUT_QOS,
    PROMPT_QOS,
    SERVICE_QOS,
    image_qos,
)
from mambatrack_ros.node.stats import NodeStats
from mambatrack_ros.pipeline import InputError, TrackingPipeline, check_box, check_prompt
from mambatrack_ros.runtime_threads import apply_threads
from mambatrack_ros.tracking.tracker import TrackState
from msg_adapters import MessageFieldError, answer, requested_flag, roi_to_box, string_text
from msg_adapters.cdr import compressed_from_cdr, image_from_cdr
from msg_adapters.diagnostics import make_diagnostics

ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
"""Parameters rclpy declares on every node itself."""
ERROR_HOLD_S = 5.0  # a worker error keeps /diagnostics at ERROR this long, so a monitor cannot miss it


def _plain(value: Any) -> Any:
    """Parameter arrays arrive as array.array; validation works on lists."""
    return list(value) if isinstance(value, array.array) else value


class MambaTrackNode(LifecycleNode):
    """The tracker node; one class for both entry points.

    ``managed=True`` (``mambatrack_lifecycle_node``): a ROS 2 managed node with the standard lifecycle
    services; configure loads the model, activate opens the topics and starts the worker, deactivate closes
    them (no frame is processed or published while inactive, the model stays), cleanup frees the model.
    ``managed=False`` (``mambatrack_node``): no lifecycle services; ``start()`` configures and activates.
    """

    def __init__(self, *, managed: bool = False, **kwargs: Any) -> None:
        super().__init__("mambatrack", enable_communication_interface=managed, **kwargs)
        self._managed = managed
        self._routes = route_to_ros(self.get_logger())
        for name, opt in PARAMETERS.items():
            self.declare_parameter(name, opt.default, descriptor(opt))
        self._settings: NodeSettings | None = None
        self._pipeline: TrackingPipeline | None = None
        self._configure_error: Exception | None = None
        self._throttle = LogThrottle()
        self._stats = NodeStats()
        self._mailbox = Mailbox()
        self._worker: threading.Thread | None = None
        self._endpoints: list = []  # what activate created and deactivate destroys
        self._image_subs: list = []
        self._diag_timer = None
        self._last_enhanced = False
        self._forget_track()
        self._threads = 0
        self._tracks_before = 0
        self._namesakes = False  # another node has this one's name and namespace
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.finalized = threading.Event()
        """Set by the shutdown transition: the process may exit."""
        # Sim time going back (a bag played with --loop): the track and the latencies belong to the old timeline.
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1), on_clock_change=False),
            post_callback=self._on_clock_jump)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._warn_unknown_overrides()
        if managed:
            self._refuse_unregistered_transitions()

    def _warn_unknown_overrides(self) -> None:
        """A ``-p name:=value`` or params-file entry that names no declared parameter is dropped by rclpy without
        a word, so a misspelt ``score_treshold`` would leave the default in force unseen.
        """
        for name in sorted(set(self._parameter_overrides) - set(PARAMETERS)):
            if name in ROS_OWN_PARAMETERS or name.startswith("qos_overrides."):
                continue
            close = difflib.get_close_matches(name, PARAMETERS, n=1)
            self.get_logger().warning(f"parameter {name!r} is not one of this node's, so it is ignored"
                                      + (f"; did you mean {close[0]!r}?" if close else ""))

    def _refuse_unregistered_transitions(self) -> None:
        """A transition the current state lacks gets success=False from rclpy when it is named by label, but an
        exception when it comes by id, as lifecycle managers send it; that exception would end the executor's spin
        and with it the process. Refused here as the label path refuses it.
        """
        service = self._service_change_state
        change_state = service.callback

        def guarded(request: ChangeState.Request, response: ChangeState.Response) -> ChangeState.Response:
            try:
                return change_state(request, response)
            except RCLError as err:
                state = self._state_machine.current_state[1]
                self.get_logger().warning(f"lifecycle transition id {request.transition.id} refused in state "
                                          f"{state}: {str(err).strip()}")
                response.success = False
                return response

        service.callback = guarded

    # --- life cycle ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Configure + activate, for the plain node; raises the reason when the model cannot be loaded."""
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise self._configure_error or RuntimeError("configure failed")
        if self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise RuntimeError("activate failed")

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters and load the model and prompt encoder (the slow part, done once)."""
        self._configure_error = None
        try:
            settings = settings_from_values(self._parameter_values())
            self._threads = apply_threads(settings.threads)  # before the model's first op
            pipeline = TrackingPipeline(settings.tracker, settings.initial_roi, settings.initial_prompt,
                                        settings.max_prompt_length, scale_16bit=settings.scale_16bit,
                                        tracks_before=self._tracks_before)
            pipeline.warm_up()
        except Exception as err:  # bad parameters, a checkpoint that does not load, CUDA asked for but absent
            self._configure_error = err
            if self._managed:  # the plain node's caller reports it (one line, then exits)
                self.get_logger().error(f"configure failed, still unconfigured: {type(err).__name__}: {err}")
            return TransitionCallbackReturn.FAILURE
        self._settings, self._pipeline = settings, pipeline
        if self._managed:
            self.get_logger().info(f"configured: checkpoint {settings.tracker.checkpoint!r} on {pipeline.device}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Open the topics and services and start the worker."""
        s = self._settings
        self._detections_pub = self.create_publisher(Detection2DArray, "detections", DETECTIONS_QOS)
        self._enhanced_pub = self.create_publisher(Image, "enhanced_image", IMAGE_OUT_QOS)
        self._debug_pub = self.create_publisher(Image, "debug_image", IMAGE_OUT_QOS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self._endpoints = [self._detections_pub, self._enhanced_pub, self._debug_pub, self._diagnostics_pub,
                           self.create_subscription(String, "prompt", self._on_prompt, PROMPT_QOS),
                           self.create_subscription(RegionOfInterest, "init_roi", self._on_roi, COMMAND_QOS),
                           self.create_service(SetBool, "enable", self._on_enable, qos_profile=SERVICE_QOS),
                           self.create_service(Trigger, "reset", self._on_reset, qos_profile=SERVICE_QOS)]
        self._subscribe_images()
        self._start_diagnostics_timer()
        self._mailbox.reopen()
        self._worker = threading.Thread(target=self._work_loop, name="mambatrack-worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"mambatrack ready: checkpoint {s.tracker.checkpoint!r} on {self._pipeline.device}, "
            f"{self._threads} thread(s), enhance {s.tracker.enhance_mode}, image QoS {s.image_reliability} depth 1"
            f"{' (+ image/compressed)' if s.subscribe_compressed else ''}, "
            f"{self._start_line(s)}")
        return TransitionCallbackReturn.SUCCESS

    def _start_line(self, s: NodeSettings) -> str:
        """What the worker will do first; after deactivate and activate, the track kept goes on."""
        if self._pipeline.state is not TrackState.IDLE:
            return f"track {self._pipeline.track_id} goes on"
        return "waiting for init_roi" if s.initial_roi is None else f"initial ROI {s.initial_roi}"

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop the worker (it finishes the frame in hand) and close the topics; the model stays loaded."""
        self._close_endpoints()
        if self._managed:
            self.get_logger().info("deactivated: no frames are processed until activate")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the model; pending commands go with it. Track ids go on after the next configure, so a consumer
        never takes a new track for the one before the cleanup.
        """
        self._tracks_before = self._pipeline.tracks_started
        self._pipeline, self._settings, self._mailbox = None, None, Mailbox()
        self._forget_track()
        if self._managed:
            self.get_logger().info("cleaned up: model freed")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._close_endpoints()
        self._pipeline = None
        self.finalized.set()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """An unexpected exception in a transition: back to unconfigured, with nothing open."""
        self._close_endpoints()
        if self._pipeline is not None:
            self._tracks_before = self._pipeline.tracks_started
        self._pipeline, self._settings = None, None
        self.get_logger().error(f"lifecycle transition failed from {state.label}; back to unconfigured")
        return TransitionCallbackReturn.SUCCESS

    def close(self) -> None:
        """Stop the worker and unhook logging; call before destroy_node (and before the context goes)."""
        self._close_endpoints()
        unroute(self._routes)

    def _close_endpoints(self) -> None:
        self._mailbox.close()
        if self._worker is not None:
            self._worker.join(timeout=30.0)
            self._worker = None
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        for sub in self._image_subs:
            self.destroy_subscription(sub)
        self._image_subs = []
        for entity in self._endpoints:
            destroy = {Publisher: self.destroy_publisher, Service: self.destroy_service}.get(
                type(entity), self.destroy_subscription)
            destroy(entity)
        self._endpoints = []

    @property
    def active(self) -> bool:
        return self._worker is not None

    def _parameter_values(self) -> dict[str, Any]:
        return {name: _plain(self.get_parameter(name).value) for name in PARAMETERS}

    def _subscribe_images(self) -> None:
        for sub in self._image_subs:
            self.destroy_subscription(sub)
        qos = image_qos(self._settings.image_reliability)
        # raw=True: the callback keeps the serialized bytes; only frames the worker takes are read (zero-copy)
        self._image_subs = [self.create_subscription(Image, "image", self._on_image, qos, raw=True)]
        if self._settings.subscribe_compressed:
            self._image_subs.append(self.create_subscription(CompressedImage, "image/compressed",
                                                             self._on_compressed, qos, raw=True))

    def _warn_of_namesakes(self) -> None:
        """Another node of this name and namespace shares every topic and service with this one, so the two answer
        each other's cameras and resets, and nothing in ROS says so. Checked at each diagnostics tick (nodes
        appear at any time); warned once each time one appears.
        """
        mine = (self.get_name(), self.get_namespace())
        namesakes = self.get_node_names_and_namespaces().count(mine) > 1
        if namesakes and not self._namesakes:
            self.get_logger().warning(
                f"another node is named {self.get_fully_qualified_name()}: the two share their topics and services, "
                "so their detections and diagnostics mix; give each its own namespace (-r __ns:=/uavN) or name "
                "(-r __node:=NAME)")
        self._namesakes = namesakes

    def _start_diagnostics_timer(self) -> None:
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
        self._diag_timer = self.create_timer(self._settings.diagnostics_period, self._publish_diagnostics,
                                             clock=self._steady)

    # --- executor side --------------------------------------------------------------------------------------

    def _warn(self, text: str, key: str | None = None) -> None:
        line = self._throttle.line(text, key)
        if line is not None:  # each caller logs its line itself: rclpy refuses one call site at two severities
            self.get_logger().warning(line)

    def _on_image(self, raw: bytes) -> None:
        self._post(raw, image_from_cdr)

    def _on_compressed(self, raw: bytes) -> None:
        self._post(raw, compressed_from_cdr)

    def _post(self, raw: bytes, reader) -> None:
        self._stats.received()
        if self._settings.enabled:
            self._mailbox.post_frame((raw, reader, time.perf_counter()))

    def _on_prompt(self, msg: String) -> None:
        try:
            self._mailbox.post_prompt(check_prompt(string_text(msg), self._settings.max_prompt_length))
        except InputError as err:
            self._warn(f"prompt topic: {err}")

    def _on_roi(self, msg: RegionOfInterest) -> None:
        try:
            self._mailbox.post_roi(check_box(roi_to_box(msg)))
        except (MessageFieldError, InputError) as err:
            self._warn(f"init_roi topic: {err}; the track goes on unchanged")

    def _on_enable(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        flag = requested_flag(request)
        result = self.set_parameters([Parameter("enabled", value=flag)])[0]
        return answer(response, result.successful,
                      ("enabled" if flag else "disabled") if result.successful else result.reason)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self._mailbox.post_reset()
        self.get_logger().info("reset requested: tracking stops until the next init_roi")
        return answer(response, True, "reset: idle until the next init_roi")

    def _on_clock_jump(self, jump: TimeJump) -> None:
        self._mailbox.post_reset()
        self._stats.clear_latencies()
        self._warn(  # keyed without the amount: a clock stepping to and fro repeats it
            f"ROS time jumped back {-jump.delta.nanoseconds / 1e9:.3f} s (a bag restarted?): track reset and latency "
            "statistics restarted; idle until the next init_roi", key="clock jumped back")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate the whole new set, apply it, or reject it with the reason; the old values stay on rejection.

        Unconfigured, nothing is loaded to apply them to: configure validates them.
        """
        old = self._settings
        if old is None or self._pipeline is None:
            return SetParametersResult(successful=True)
        values = self._parameter_values()
        values.update({p.name: _plain(p.value) for p in params if p.name in PARAMETERS})
        try:
            new = settings_from_values(values)
        except ValueError as err:
            return SetParametersResult(successful=False, reason=str(err))
        if new.threads != old.threads:  # torch fixes the worker thread's pool at its first op
            return SetParametersResult(successful=False, reason="parameter threads is only read at start: "
                                       "restart the node to change it")
        if new.tracker != old.tracker:
            try:
                self._pipeline.reconfigure(new.tracker)
            except Exception as err:  # a checkpoint that does not load, CUDA asked for but absent, ...
                return SetParametersResult(successful=False, reason=f"cannot apply tracker settings: {err}")
        self._settings = new
        self._pipeline.max_prompt_chars = new.max_prompt_length
        self._pipeline.scale_16bit = new.scale_16bit
        if self.active:
            if (new.image_reliability, new.subscribe_compressed) != (old.image_reliability, old.subscribe_compressed):
                self._subscribe_images()
            if new.diagnostics_period != old.diagnostics_period:
                self._start_diagnostics_timer()
        if new.initial_roi is not None and new.initial_roi != old.initial_roi:
            self._mailbox.post_roi(new.initial_roi)
        if new.initial_prompt and new.initial_prompt != old.initial_prompt:
            self._mailbox.post_prompt(new.initial_prompt)
        changed = sorted(p.name for p in params if p.name in PARAMETERS)
        if changed:
            self.get_logger().info(f"parameters applied: {', '.join(changed)}")
        return SetParametersResult(successful=True)

    def _publish_diagnostics(self) -> None:
        self._warn_of_namesakes()
        window = self._stats.snapshot()
        lat = sorted(window.latencies_ms)
        state = self._last_state
        enabled = self._settings.enabled
        if self._stats.seconds_since_error() < ERROR_HOLD_S:
            level, message = "error", f"worker error: {self._stats.last_error}"
        elif not enabled:
            level, message = "ok", "disabled"
        elif state.is_lost or window.rejected:
            level = "warn"
            message = {TrackState.LOST: "target lost",
                       TrackState.REDETECTING: f"target lost {self._last_search[0]} frames: re-detecting, "
                                               f"{self._last_search[1]:.0%} of the frame searched"
                       }.get(state, f"{window.rejected} images rejected")
        else:
            level, message = "ok", "tracking" if state is TrackState.TRACKING else "idle: waiting for init_roi"
        values = {
            "state": str(state), "enabled": enabled, "track_id": self._pipeline.track_id,
            "prompt": self._pipeline.prompt, "score": "" if self._last_score is None else self._last_score,
            "enhancer": "on" if self._last_enhanced else "off", "device": self._pipeline.device,
            "frames_lost": self._last_search[0], "redetect_coverage": self._last_search[1],
            "size_scale": "{:.3f} x {:.3f}".format(*self._last_size_scale),
            "rate_hz": window.processed / window.seconds if window.seconds > 0 else 0.0,
            "input_rate_hz": window.received / window.seconds if window.seconds > 0 else 0.0,
            "latency_ms_mean": sum(lat) / len(lat) if lat else "",
            "latency_ms_max": lat[-1] if lat else "",
            **{f"stage_{name}_ms": value for name, value in window.stage_ms.items()},
            "frames_received": window.total_received, "frames_processed": window.total_processed,
            "frames_dropped": self._mailbox.dropped, "frames_rejected": window.total_rejected,
            "worker_errors": window.total_errors, "last_error": self._stats.last_error,
        }
        self._diagnostics_pub.publish(make_diagnostics(
            self.get_clock().now().nanoseconds, f"{self.get_fully_qualified_name()}: tracker",
            self._pipeline.device, level, message, values))

    # --- worker side ------------------------------------------------------------------------------------------

    def _work_loop(self) -> None:
        while (work := self._mailbox.take()) is not None:
            self._guarded(self._apply_commands, work)
            if work.frame is not None:
                self._guarded(self._process, work.frame)

    def _guarded(self, step, *args: Any) -> None:
        """Run one worker step; bad input is a warning, anything else an error on the log and diagnostics."""
        try:
            step(*args)
        except MessageFieldError as err:  # ImageFormatError, or a header stamp out of range
            self._stats.rejected()
            self._warn(f"image ignored: {err}")
        except InputError as err:
            self._warn(str(err))
        except Exception as err:
            text = f"{type(err).__name__}: {err}"
            self._stats.error(text)
            suppressed = self._throttle.check(text)
            if suppressed is not None:
                self.get_logger().error(f"worker error (node keeps running): {text}\n{traceback.format_exc()}")

    def _forget_track(self) -> None:
        """The last frame's track figures for /diagnostics, back to idle (start, reset, cleanup)."""
        self._last_state: TrackState = TrackState.IDLE
        self._last_score: float | None = None
        self._last_search = (0, 0.0)  # (frames lost, share of the frame re-detection has searched)
        self._last_size_scale = (1.0, 1.0)  # the track's size_calibration factors (width, height)

    def _apply_commands(self, work: Work) -> None:
        if work.reset:
            self._pipeline.reset()
            self._forget_track()
        if work.prompt is not None and self._pipeline.on_prompt(work.prompt):
            # throttled: a publisher cycling prompts would fill the console; /diagnostics shows the current one
            line = self._throttle.line(f"prompt set: {self._pipeline.prompt!r}")
            if line is not None:
                self.get_logger().info(line)
        if work.roi is not None:
            self._pipeline.on_roi(work.roi)

    def _process(self, posted: tuple[bytes, Any, float]) -> None:
        raw, reader, posted_at = posted
        start = time.perf_counter()
        msg = reader(raw)
        settings = self._settings
        want_enhanced = settings.publish_enhanced_image and self._enhanced_pub.get_subscription_count() > 0
        want_debug = settings.publish_debug_image and self._debug_pub.get_subscription_count() > 0
        out = self._pipeline.process(msg, want_enhanced=want_enhanced, want_debug=want_debug)
        self._detections_pub.publish(out.detections)
        if out.enhanced is not None:
            self._enhanced_pub.publish(out.enhanced)
        if out.debug is not None:
            self._debug_pub.publish(out.debug)
        stages = {"wait": (start - posted_at) * 1e3, **out.timings_ms,
                  "publish": (time.perf_counter() - start) * 1e3 - sum(out.timings_ms.values())}
        latency_ms = (self.get_clock().now().nanoseconds - out.stamp_ns) / 1e6
        self._stats.processed(latency_ms if latency_ms >= 0 else None, stages)
        result = out.result
        state = TrackState.IDLE if result is None else result.state
        if out.started:
            width, height = result.size_scale
            calibrated = "" if result.size_scale == (1.0, 1.0) else (
                f"; reported sizes x{width:.2f} wide, x{height:.2f} tall (size_calibration)")
            self.get_logger().info(f"track {out.track_id} started at {tuple(round(v, 1) for v in result.box)}"
                                   f"{calibrated}")
        elif state is not self._last_state:
            self.get_logger().info(f"track {out.track_id}: {self._last_state} -> {state}")
        self._last_state = state
        self._last_score = None if result is None else result.score
        self._last_enhanced = bool(result is not None and result.enhanced)
        lost = result is not None and result.state.is_lost
        self._last_search = (result.low_score_frames, result.coverage) if lost else (0, 0.0)
        self._last_size_scale = (1.0, 1.0) if result is None else result.size_scale
