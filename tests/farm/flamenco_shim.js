// A stand-in for the Flamenco 3 Manager's job compiler, written from Flamenco's job-type documentation
// (https://flamenco.blender.org/usage/job-types/): it runs a job type's compileJob(job) with the
// globals a job type sees (author.Task, author.Command, path, print, frameChunker) and prints the
// job type's settings and the task graph as JSON: {settings: [...], tasks: [{name, type, commands:
// [{name, parameters}], dependencies: [names]}], printed: [...]}.
//
//     node flamenco_shim.js JOB_TYPE.js SETTINGS.json
"use strict";
const fs = require("fs");
const nodePath = require("path");
const vm = require("vm");

class Task {
    constructor(name, type) {
        this.name = name;
        this.type = type;
        this.commands = [];
        this.dependencies = [];
    }
    addCommand(command) {
        this.commands.push(command);
    }
    addDependency(task) {
        if (!(task instanceof Task)) throw new Error(`addDependency needs a task, got ${task}`);
        this.dependencies.push(task.name);
    }
}

// "1-10,20" -> [1..10, 20]
function parseFrames(text) {
    const frames = [];
    for (const part of String(text).split(",")) {
        const p = part.trim();
        if (!p) continue;
        const m = /^(-?\d+)\s*(?:-|\.\.)\s*(-?\d+)$/.exec(p);
        if (m) {
            const a = Number(m[1]), b = Number(m[2]);
            if (b < a) throw new Error(`bad frame range ${p}`);
            for (let f = a; f <= b; f++) frames.push(f);
        } else if (/^-?\d+$/.test(p)) {
            frames.push(Number(p));
        } else {
            throw new Error(`bad frame range ${p}`);
        }
    }
    return frames;
}

// Consecutive frames as "a-b", others separated by commas, as Flamenco's chunks read.
function compact(frames) {
    const parts = [];
    let start = frames[0], prev = frames[0];
    for (const f of frames.slice(1).concat([null])) {
        if (f !== null && f === prev + 1) {
            prev = f;
            continue;
        }
        parts.push(start === prev ? `${start}` : `${start}-${prev}`);
        start = prev = f;
    }
    return parts.join(",");
}

function frameChunker(frames, chunkSize) {
    const all = parseFrames(frames);
    const size = Math.max(1, Number(chunkSize) || 1);
    const chunks = [];
    for (let i = 0; i < all.length; i += size) chunks.push(compact(all.slice(i, i + size)));
    return chunks;
}

const path = {
    join: (...parts) => nodePath.posix.join(...parts),
    basename: (p) => nodePath.posix.basename(p),
    dirname: (p) => nodePath.posix.dirname(p),
    stem: (p) => nodePath.posix.parse(p).name,
};

const [jobTypeFile, settingsFile] = process.argv.slice(2);
const tasks = [];
const printed = [];
const context = vm.createContext({
    author: {
        Task: (name, type) => new Task(name, type),
        Command: (name, parameters) => ({ name, parameters }),
    },
    path,
    frameChunker,
    print: (...args) => printed.push(args.map(String).join(" ")),
});
vm.runInContext(fs.readFileSync(jobTypeFile, "utf8"), context, { filename: jobTypeFile });
const jobType = vm.runInContext("JOB_TYPE", context);
const settings = JSON.parse(fs.readFileSync(settingsFile, "utf8"));
// Settings not given take their declared defaults, as the Manager fills them in.
for (const s of jobType.settings) {
    if (!(s.key in settings) && "default" in s) settings[s.key] = s.default;
}
const job = { name: "test job", settings, created: new Date(0), addTask: (t) => tasks.push(t) };
try {
    context.compileJob(job);
} catch (err) {
    process.stdout.write(JSON.stringify({ error: String(err), printed }) + "\n");
    process.exit(3);
}
process.stdout.write(JSON.stringify({ settings: jobType.settings, tasks, printed }) + "\n");
