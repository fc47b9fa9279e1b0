// SPDX-License-Identifier: GPL-3.0-or-later
//
// FaceLBS: bake every take of a capture day onto one face, then render each take, on Flamenco 3.
// Put this file in the Manager's `scripts/` folder (next to flamenco-manager) and restart the Manager;
// the job type appears in the Flamenco add-on's submission panel. See the README, "Render farm".
//
// Tasks: one bake task per take (FaceLBS's command line, scripts/facelbs.py, run by the Worker's
// Blender), then that take's render tasks in chunks of frames (each depends on the take's bake), then
// one preview video per take (depends on all the take's chunks). A take's results go to
// <output_root>/<take>/: <take>.blend, frames/######.png, <take>.mp4.

const JOB_TYPE = {
    label: "FaceLBS Bake and Render",
    description: "Bake marker takes onto a face with FaceLBS, one .blend per take, and render each take",
    settings: [
        // The scene and the face in it.
        { key: "blendfile", type: "string", required: true, visible: "web",
          description: "The scene .blend with the face (the file being submitted)" },
        { key: "face", type: "string", required: true, eval: "C.object.name if C.object else ''",
          description: "Name of the face mesh object in the scene" },

        // The takes: a folder and a pattern, listed when the job is submitted (the Manager cannot see
        // the files), or a list typed in, separated by semicolons.
        { key: "takes_folder", type: "string", subtype: "dir_path", required: false, visible: "submission",
          description: "Folder of the capture files (C3D, TRC, CSV, TSV)" },
        { key: "takes_pattern", type: "string", default: "*.c3d;*.trc;*.csv;*.tsv", visible: "submission",
          description: "Which files of the folder are takes (glob patterns, separated by semicolons)" },
        { key: "takes", type: "string", required: true,
          eval: "';'.join(sorted({str(p) for pat in settings.takes_pattern.split(';') if pat.strip() " +
                "for p in Path(abspath(settings.takes_folder)).glob(pat.strip())}))",
          description: "The take files, separated by semicolons (filled from the folder on submission)" },

        // Bake options: FaceLBS's own command-line flags.
        { key: "align", type: "string", default: "AUTO", choices: ["AUTO", "NONE"],
          description: "Align each capture to the face (AUTO) or take its coordinates as they are" },
        { key: "method", type: "string", default: "GEODESIC", choices: ["GEODESIC", "EUCLIDEAN"],
          description: "How vertices join their nearest feature point's cluster" },
        { key: "falloff", type: "string", default: "SMOOTH", choices: ["PAPER_AXIS", "LINEAR", "SMOOTH"],
          description: "Cluster weights: the paper's per-axis clusters, or seam-free ones" },
        { key: "bake_args", type: "string", default: "",
          description: "More FaceLBS flags for every bake, as on the command line (e.g. --units CM --up-axis Y)" },

        // Rendering.
        { key: "render", type: "bool", default: true, description: "Render each take after its bake" },
        { key: "frames", type: "string", required: true, eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
          description: "Frames to render of every take (a take shorter than this holds its last pose)" },
        { key: "chunk_size", type: "int32", default: 25, propargs: { min: 1 },
          description: "Frames per render task" },
        { key: "fps", type: "float", eval: "C.scene.render.fps / C.scene.render.fps_base", visible: "hidden" },

        // Where things go, and where the Workers find FaceLBS.
        { key: "output_root", type: "string", subtype: "dir_path", required: true, visible: "submission",
          description: "Each take's .blend, frames and video go to <output_root>/<take>/" },
        { key: "facelbs_cli", type: "string", subtype: "file_path", required: true, visible: "submission",
          description: "scripts/facelbs.py as the Workers see it: it uses the installed FaceLBS extension " +
                       "when it is enabled there, else the repository's addon package next to it" },
    ],
};

// Path-safe name of a take: its file name without the extension.
function takeName(file) {
    return path.stem(file).replace(/[^A-Za-z0-9_.-]+/g, "_");
}

// The take files of the setting (semicolons or new lines), in the order given, each once.
function takeFiles(settings) {
    const seen = new Set();
    const files = [];
    for (const part of String(settings.takes || "").split(/[;\n]/)) {
        const file = part.trim();
        if (file && !seen.has(file)) {
            seen.add(file);
            files.push(file);
        }
    }
    return files;
}

// A command line's extra flags ("--units CM --up-axis Y"): split on white space, quotes kept together.
function splitArgs(text) {
    const out = [];
    const re = /"([^"]*)"|'([^']*)'|(\S+)/g;
    let m;
    while ((m = re.exec(String(text || ""))) !== null) {
        out.push(m[1] !== undefined ? m[1] : m[2] !== undefined ? m[2] : m[3]);
    }
    return out;
}

function compileJob(job) {
    const settings = job.settings;
    const files = takeFiles(settings);
    if (files.length === 0) {
        throw "FaceLBS: no takes: give a takes folder with capture files, or list them in 'takes'";
    }
    const names = new Set();
    for (const file of files) {
        const name = takeName(file);
        if (names.has(name)) {
            throw `FaceLBS: two takes are both named ${name}: rename one of the files`;
        }
        names.add(name);
    }
    for (const file of files) {
        const name = takeName(file);
        const dir = path.join(settings.output_root, name);
        const blend = path.join(dir, `${name}.blend`);
        const bake = authorBakeTask(settings, file, name, blend);
        job.addTask(bake);
        if (!settings.render) {
            continue;
        }
        const renders = authorRenderTasks(settings, name, dir, blend);
        for (const task of renders) {
            task.addDependency(bake);
            job.addTask(task);
        }
        const video = authorVideoTask(settings, name, dir);
        if (video) {
            for (const task of renders) {
                video.addDependency(task);
            }
            job.addTask(video);
        }
    }
}

function authorBakeTask(settings, file, name, blend) {
    const task = author.Task(`bake-${name}`, "misc");
    const args = [
        "-b", settings.blendfile,
        "--python", settings.facelbs_cli,
        "--",
        "--mesh", settings.face,
        "--track", file,
        "--take-name", name,
        "--align", settings.align,
        "--method", settings.method,
        "--falloff", settings.falloff,
        ...splitArgs(settings.bake_args),
        "--frames", settings.frames,
        "--out", blend,
    ];
    task.addCommand(author.Command("exec", { exe: "{blender}", args: args }));
    return task;
}

function authorRenderTasks(settings, name, dir, blend) {
    const tasks = [];
    for (const chunk of frameChunker(settings.frames, settings.chunk_size)) {
        const task = author.Task(`render-${name}-${chunk}`, "blender");
        task.addCommand(author.Command("blender-render", {
            exe: "{blender}",
            exeArgs: "{blenderArgs}",
            argsBefore: [],
            blendfile: blend,
            args: [
                "--render-output", path.join(dir, "frames", "######"),
                "--render-format", "PNG",
                "--render-frame", chunk.replaceAll("-", ".."), // Blender's notation for a range
            ],
        }));
        tasks.push(task);
    }
    return tasks;
}

function authorVideoTask(settings, name, dir) {
    if (!settings.fps) {
        print("FaceLBS: no frame rate known, no preview video for", name);
        return null;
    }
    const task = author.Task(`video-${name}`, "ffmpeg");
    task.addCommand(author.Command("frames-to-video", {
        exe: "ffmpeg",
        fps: settings.fps,
        inputGlob: path.join(dir, "frames", "*.png"),
        outputFile: path.join(dir, `${name}.mp4`),
        args: ["-c:v", "h264", "-crf", "20", "-g", "18", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
               "-pix_fmt", "yuv420p", "-r", settings.fps, "-y"],
    }));
    return task;
}
