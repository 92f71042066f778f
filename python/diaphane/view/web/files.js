// Files the viewer saves and loads: downloads of JSON objects and PNG blobs,
// and a JSON file the user picks (the same scene and transfer-function files
// the command line reads: Scene.to_dict and TransferFunction.to_dict).

export function downloadBlob(blob, name) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 10000);
}

export function downloadJSON(obj, name) {
  downloadBlob(new Blob([JSON.stringify(obj, null, 2) + "\n"], { type: "application/json" }), name);
}

// Ask for a JSON file through `input` (a hidden <input type=file>); resolves to
// the parsed object, rejects with a message naming the file.
export function pickJSON(input) {
  return new Promise((resolve, reject) => {
    input.value = "";
    input.onchange = async () => {
      const file = input.files && input.files[0];
      if (!file) return;
      try {
        resolve(JSON.parse(await file.text()));
      } catch (e) {
        reject(new Error(`${file.name}: not valid JSON (${e.message})`));
      }
    };
    input.click();
  });
}

// What a file holds: "scene" (a diaphane scene file), "preset" (a preset file,
// built for the data by the server), "transfer_function", or null.
export function kindOf(obj) {
  if (obj && typeof obj === "object" && "diaphane_scene" in obj) return "scene";
  if (obj && typeof obj === "object" && "diaphane_preset" in obj) return "preset";
  if (obj && typeof obj === "object" && Array.isArray(obj.colors) && Array.isArray(obj.opacities)) return "transfer_function";
  return null;
}
