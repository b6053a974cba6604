"""Preferences (service URL, key, CLI), the scene's settings, the operator and the sidebar panel."""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty

from . import client, keying, names

ADDON = __package__  # "imitator_blender", or "bl_ext.<repo>.imitator_blender" as an extension


def prefs(context):
    return context.preferences.addons[ADDON].preferences


class ImitatorPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON

    service_url: StringProperty(
        name="Service URL", default="", description="e.g. http://127.0.0.1:8000; empty: run the local imitator CLI"
    )
    api_key: StringProperty(
        name="API key", default="", subtype="PASSWORD", description="Sent as 'Authorization: Bearer <key>'"
    )
    cli: StringProperty(
        name="CLI command",
        default="imitator",
        description="The imitator command (a path, or a command line such as "
        "'/path/.venv/bin/imitator'), used when no service URL is set",
    )
    timeout: FloatProperty(name="Timeout (s)", default=300.0, min=5.0, max=3600.0)

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "service_url")
        col.prop(self, "api_key")
        col.prop(self, "cli")
        col.prop(self, "timeout")


class ImitatorSceneSettings(bpy.types.PropertyGroup):
    source: EnumProperty(
        name="Audio",
        items=[("FILE", "File", "An audio file"), ("STRIP", "Sound strip", "The sequencer's active sound strip")],
    )
    audio_path: StringProperty(name="Audio file", subtype="FILE_PATH", default="")
    profile: StringProperty(
        name="Profile",
        default="",
        description="Service: a profile id; local CLI: an exported profile directory. Empty: the generic style",
    )
    text: StringProperty(
        name="Transcript", default="", description="Optional: the words spoken; every m/b/p then closes on its phones"
    )
    visemes: EnumProperty(
        name="Visemes",
        default="AUTO",
        items=[
            ("AUTO", "Auto", "Key viseme_* shape keys only when no ARKit mouth key is matched"),
            ("ON", "On", "Also key viseme_* shape keys"),
            ("OFF", "Off", "Never key viseme_* shape keys"),
        ],
    )
    add_sound: BoolProperty(
        name="Add sound strip", default=True, description="Put the audio file in the sequencer, so playback has sound"
    )


def _audio(context, s) -> tuple[Path, int]:
    """The audio and the frame the animation starts at (a strip's own start)."""
    scene = context.scene
    if s.source == "STRIP":
        ed = scene.sequence_editor
        strip = ed.active_strip if ed is not None else None
        if strip is None or strip.type != "SOUND":
            raise client.ImitatorError("select a sound strip in the sequencer (or choose Audio: File)")
        return Path(bpy.path.abspath(strip.sound.filepath)), int(strip.frame_start)
    if not s.audio_path:
        raise client.ImitatorError("choose an audio file")
    return Path(bpy.path.abspath(s.audio_path)), int(scene.frame_start)


def animate(context, obj=None) -> dict:
    """The operator's work, callable from scripts: returns the keying report (keying.apply)."""
    s, p = context.scene.imitator, prefs(context)
    obj = obj or context.active_object
    if obj is None or getattr(obj.data, "shape_keys", None) is None:
        raise client.ImitatorError("the active object has no shape keys")
    audio, start = _audio(context, s)
    req = dict(audio=audio, profile=s.profile.strip(), text=s.text.strip())

    def get(fmt):
        return client.fetch(client.Request(format=fmt, **req), p.service_url, p.api_key, p.cli, p.timeout)

    arkit = get("arkit")
    plan = names.plan([kb.name for kb in obj.data.shape_keys.key_blocks])
    want_visemes = plan.visemes and (s.visemes == "ON" or (s.visemes == "AUTO" and not plan.mouth_driven()))
    visemes = get("visemes") if want_visemes else None
    wm = context.window_manager
    wm.progress_begin(0, 100)
    try:
        report = keying.apply(
            obj,
            arkit,
            context.scene,
            start=start,
            visemes=visemes,
            progress=lambda i, n: wm.progress_update(int(100 * i / max(n, 1))),
        )
    finally:
        wm.progress_end()
    report["warnings"] = []
    if s.source == "FILE" and s.add_sound:
        scene = context.scene
        ed = scene.sequence_editor or scene.sequence_editor_create()
        if not any(st.type == "SOUND" and Path(bpy.path.abspath(st.sound.filepath)) == audio for st in ed.sequences):
            try:
                ed.sequences.new_sound(audio.name, str(audio), channel=1, frame_start=start)
            except RuntimeError as e:  # e.g. the PyPI bpy module, built without Audaspace: keys stay valid
                report["warnings"].append(f"no sound strip added: {e}".strip())
    return report


class IMITATOR_OT_animate(bpy.types.Operator):
    """Animate the active object's shape keys from speech"""

    bl_idname = "imitator.animate"
    bl_label = "Animate from speech"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and getattr(obj.data, "shape_keys", None) is not None

    def execute(self, context):
        try:
            r = animate(context)
        except (client.ImitatorError, ValueError, OSError) as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report(
            {"INFO"},
            f"keyed {len(r['keyed'])} shape keys, {r['frames']} frames at {r['fps']} fps "
            f"(frames {r['start']}-{r['end']})",
        )
        if r["unmatched"]:
            self.report({"WARNING"}, "not driven (unknown names): " + ", ".join(r["unmatched"]))
        for w in r["warnings"]:
            self.report({"WARNING"}, w)
        context.scene["imitator_last_report"] = r  # for scripts and the panel
        return {"FINISHED"}


class IMITATOR_PT_panel(bpy.types.Panel):
    bl_label = "Imitator"
    bl_idname = "IMITATOR_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Imitator"

    def draw(self, context):
        s, col = context.scene.imitator, self.layout.column()
        col.prop(s, "source", expand=True)
        if s.source == "FILE":
            col.prop(s, "audio_path")
            col.prop(s, "add_sound")
        col.prop(s, "profile")
        col.prop(s, "text")
        col.prop(s, "visemes")
        url = prefs(context).service_url.strip()
        col.label(text=f"Service: {url}" if url else "Local CLI (no service URL set)", icon="URL")
        col.operator(IMITATOR_OT_animate.bl_idname, icon="SOUND")
        last = context.scene.get("imitator_last_report")
        if last:
            col.label(text=f"Last: {len(last['keyed'])} keys, {last['frames']} frames")
            if last["unmatched"]:
                col.label(text="Unmatched: " + ", ".join(last["unmatched"])[:120], icon="ERROR")


CLASSES = (ImitatorPreferences, ImitatorSceneSettings, IMITATOR_OT_animate, IMITATOR_PT_panel)
