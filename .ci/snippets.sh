#!/usr/bin/env bash
# Compiles every C and C++ code block of README.md and cmake/README.md with -Wall -Wextra -Werror
# (-Wpedantic too) against the headers, so the documentation cannot drift from the API.
#
#   bash .ci/snippets.sh [INCLUDE_DIR]
#
# INCLUDE_DIR holds csflow/csflow.h and csflow/csflow.hpp (an installed prefix's include/); by default
# the repository's include/ is used. Called by .ci/capi.sh with the installed headers.
#
# Conventions for the READMEs:
# - A block fenced as ```c is compiled as C11 and as C++17 (the C header serves both); ```cpp (or
#   ```c++) as C++17. Other blocks (sh, cmake, rust, text) are ignored.
# - Every snippet gets `#include <csflow/csflow.h>` (C) or `<csflow/csflow.hpp>` (C++) plus the
#   standard headers stdio, stdlib, string, stdint in front of it.
# - A snippet that defines `main` is a whole program. Any other snippet is a fragment: it becomes the
#   body of a function (`int snippet(void) { ... return 0; }`), so it may declare variables and call
#   functions but not define functions.
# - C++ snippets may use the parts of OpenCV an integrator would (cv::Mat with data, step, cols,
#   rows, channels(), elemSize(), ptr<T>(), a (rows, cols, type) constructor, cv::imread, CV_8UC3,
#   CV_8UC1, CV_32FC2): a stand-in declared below with OpenCV's member types (`step` is a MatStep-like
#   object convertible to size_t, `cols` and `rows` are int), so narrowing and conversion errors show
#   as they would with OpenCV, without needing it.
# - A block preceded by the line `<!-- snippet: skip -->` is not compiled (none is at present).
set -euo pipefail
cd "$(dirname "$0")/.."

WORK=$(mktemp -d /tmp/csflow-snippets.XXXXXX)
trap 'rm -rf "$WORK"' EXIT
if (($# > 0)); then
    INCLUDE=$1
else
    mkdir -p "$WORK/include"
    ln -s "$PWD/include" "$WORK/include/csflow"
    INCLUDE=$WORK/include
fi

cat >"$WORK/cv_stub.hpp" <<'EOF'
// Stand-in for the OpenCV 4 API the README snippets use (types as in opencv2/core/mat.hpp).
#include <cstddef>
#include <string>
#include <vector>
namespace cv {
enum { CV_8UC1 = 0, CV_8UC3 = 16, CV_32FC2 = 13 };
struct MatStep {
    size_t value = 0;
    operator size_t() const { return value; }
};
class Mat {
public:
    Mat() = default;
    Mat(int rows_, int cols_, int type_) : rows(rows_), cols(cols_), type(type_) {
        step.value = static_cast<size_t>(cols) * elemSize();
        storage.resize(step.value * static_cast<size_t>(rows));
        data = storage.data();
    }
    int channels() const { return type == CV_8UC3 ? 3 : type == CV_32FC2 ? 2 : 1; }
    size_t elemSize() const { return type == CV_8UC3 ? 3 : type == CV_32FC2 ? 8 : 1; }
    template <class T> T* ptr(int row = 0) { return reinterpret_cast<T*>(data + step.value * row); }
    unsigned char* data = nullptr;
    MatStep step;
    int rows = 0, cols = 0;
private:
    int type = CV_8UC1;
    std::vector<unsigned char> storage;
};
inline Mat imread(const std::string&) { return Mat(436, 1024, CV_8UC3); }
}  // namespace cv
using cv::CV_8UC1;
using cv::CV_8UC3;
using cv::CV_32FC2;
EOF

# Writes each C/C++ block of $1 as $WORK/<name>-<line>.<c|cpp>.
extract() {
    awk -v out="$WORK/$(basename "$(dirname "$1")")-$(basename "$1" .md)" '
        /^<!-- snippet: skip -->$/ { skip = 1; next }
        !inblock && /^```(c|cpp|c\+\+)[[:space:]]*$/ {
            lang = substr($0, 4); gsub(/[[:space:]]/, "", lang)
            inblock = 1; start = NR; body = ""; next
        }
        inblock && /^```/ {
            if (!skip) {
                ext = (lang == "c") ? "c" : "cpp"
                file = out "-" start "." ext
                printf "%s", body > file
                close(file)
            }
            inblock = 0; skip = 0; next
        }
        inblock { body = body $0 "\n"; next }
        { if ($0 != "") skip = 0 }
    ' "$1"
}

for md in README.md cmake/README.md; do
    extract "$md"
done

flags=(-Wall -Wextra -Werror -Wpedantic -I "$INCLUDE" -c -o /dev/null)
count=0
for snippet in "$WORK"/*.c "$WORK"/*.cpp; do
    [[ -e $snippet ]] || continue
    name=$(basename "$snippet")
    ext=${snippet##*.}
    src="$WORK/wrapped-$name"
    {
        if [[ $ext == c ]]; then
            printf '#include <csflow/csflow.h>\n#include <stdint.h>\n#include <stdio.h>\n#include <stdlib.h>\n#include <string.h>\n'
        else
            printf '#include <csflow/csflow.hpp>\n#include "%s"\n#include <cstdint>\n#include <cstdio>\n#include <cstdlib>\n#include <cstring>\n' \
                "$WORK/cv_stub.hpp"
        fi
        if grep -q '\bmain *(' "$snippet"; then
            cat "$snippet"
        else
            printf 'int snippet(void);\nint snippet(void) {\n'
            cat "$snippet"
            printf 'return 0;\n}\n'
        fi
    } >"$src"
    if [[ $ext == c ]]; then
        cc -std=c11 "${flags[@]}" "$src" || { echo "snippet $name (C11) does not compile"; exit 1; }
        c++ -std=c++17 -x c++ "${flags[@]}" "$src" || { echo "snippet $name (as C++17) does not compile"; exit 1; }
    else
        c++ -std=c++17 "${flags[@]}" "$src" || { echo "snippet $name (C++17) does not compile"; exit 1; }
    fi
    echo "snippet $name compiles"
    count=$((count + 1))
done
((count > 0)) || { echo "no C/C++ snippets found: the extraction is broken"; exit 1; }
echo "$count snippets compile"
