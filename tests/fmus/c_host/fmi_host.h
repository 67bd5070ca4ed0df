/* What the plain C hosts share: FMI 2.0's callback struct and the GUID of an extracted FMU. */
#ifndef FMI_HOST_H
#define FMI_HOST_H
#include <stdio.h>
#include <string.h>

typedef void *Comp;
typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, int);
    void *componentEnvironment;
} Callbacks;

/* The GUID of the extracted FMU in DIR, from its modelDescription.xml (the FMU refuses any
 * other in fmi2Instantiate); "" if there is none. Two calls' results live at once. */
static const char *read_guid(const char *dir) {
    static char guids[2][128];
    static int next;
    char path[4096], text[8192];
    char *out = guids[next++ % 2];
    out[0] = '\0';
    snprintf(path, sizeof path, "%s/modelDescription.xml", dir);
    FILE *f = fopen(path, "r");
    if (!f) return out;
    size_t n = fread(text, 1, sizeof text - 1, f);
    fclose(f);
    text[n] = '\0';
    char *g = strstr(text, "guid=\"");
    if (g) {
        g += 6;
        size_t len = strcspn(g, "\"");
        if (len < sizeof guids[0]) {
            memcpy(out, g, len);
            out[len] = '\0';
        }
    }
    return out;
}
#endif
